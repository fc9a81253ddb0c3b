//! Training steps with the encoder and processor pass split between two threads.
//!
//! A step's batch is a union of graphs (one per force ramp with the force at the decoder, one
//! per sample otherwise), and each graph's node latents depend on that graph alone
//! ([`GraspNet::latents_at`]). So the step runs the first half of the graphs on the calling
//! thread with the model and the second half on a helper thread with a replica (its own
//! autograd leaves over the model's weights, storage shared); the calling thread stacks the two
//! halves' latents, decodes every sample and forms the loss exactly as
//! [`GraspNet::noisy_loss_shared`] (or [`GraspNet::noisy_loss`]) does, back-propagates it to the
//! latents, and both threads back-propagate their half at once. The replica's gradients are added to the model's
//! and Adam takes its step. Each thread runs half of libtorch's threads (one on a 2-core
//! machine): a pass is a long chain of small operations, and splitting each over libtorch's
//! threads spends much of the time waking and joining them (the split runs the demo's epochs
//! 1.3–1.6× faster than two intra-op threads on one union).
//!
//! The halves are the same whatever the number of threads (without a second core the helper's
//! half runs on the calling thread, after the first), so a run gives the same weights on one
//! thread or two. The losses and gradients are the plain path's up to float rounding (the
//! products run over fewer rows); `net_tests` checks it.

use std::sync::mpsc;
use std::thread::JoinHandle;

use tch::{Kind, Tensor};

use crate::adam::Adam;
use crate::graph::GraphInput;
use crate::net::{ContrastSets, GraspNet};
use crate::train::{Dataset, Sample};

/// A half of a batch's encoder and processor pass, on a model or a replica.
struct Half {
    /// The latents of the last [`Half::latents`], in its autograd graph.
    pending: Option<Tensor>,
}

impl Half {
    /// The latents of `g` at `positions` under `force` (per graph) on `net`, detached (the
    /// autograd graph stays here).
    fn latents(
        &mut self,
        net: &GraspNet,
        g: &GraphInput,
        positions: &Tensor,
        force: &Tensor,
    ) -> Tensor {
        let h = net.latents_at(g, positions, force);
        let out = h.detach();
        self.pending = Some(h);
        out
    }

    /// Back-propagates `grad`, the loss's gradient with respect to the last latents, into the
    /// gradients of the network's weights (accumulated: the caller zeroes them).
    fn backward(&mut self, grad: &Tensor) {
        let h = self
            .pending
            .take()
            .expect("latents before their backward pass");
        if grad.defined() {
            (h * grad).sum(Kind::Float).backward();
        }
    }
}

enum Job {
    Latents(GraphInput, Tensor, Tensor),
    Backward(Tensor),
}

/// The replica's side: on a helper thread, or inline on the calling thread.
enum Side {
    Thread {
        jobs: Option<mpsc::Sender<Job>>,
        latents: mpsc::Receiver<Tensor>,
        done: mpsc::Receiver<()>,
        handle: Option<JoinHandle<()>>,
    },
    Inline {
        replica: Box<GraspNet>,
        half: Half,
    },
}

/// The split training step of one model (see the module's docs).
pub struct SplitStep {
    side: Side,
    /// The model's trainable variables and the replica's, by name, in the same order.
    model_vars: Vec<Tensor>,
    replica_vars: Vec<Tensor>,
    own: Half,
}

/// A replica of `model`: a network of its configuration whose variables (weights and
/// normalisers) share the model's storage, as leaves of their own (their own gradients).
fn replica(model: &GraspNet) -> GraspNet {
    let r = GraspNet::new(model.config.clone(), model.device())
        .expect("the model's configuration is valid");
    tch::no_grad(|| {
        for (vs_r, vs_m) in [(&r.vs, &model.vs), (&r.norms.vs, &model.norms.vs)] {
            let m = vs_m.variables();
            for (name, mut t) in vs_r.variables() {
                let src = m.get(&name).expect("a replica has the model's variables");
                t.set_data(src);
            }
        }
    });
    r
}

/// Trainable variables of `net`, sorted by name.
fn trainable(net: &GraspNet) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = net
        .vs
        .variables()
        .into_iter()
        .filter(|(_, t)| t.requires_grad())
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

impl SplitStep {
    /// A split step for `model`, its second half on a helper thread with `threads / 2`
    /// libtorch threads when `threads` ≥ 2 (the caller sets its own to as many), else on the
    /// calling thread after the first. The model's weights must stay where they are (the
    /// replica shares their storage): Adam's in-place steps are fine.
    pub fn new(model: &GraspNet, threads: usize) -> Self {
        let r = replica(model);
        let model_vars: Vec<Tensor> = trainable(model).into_iter().map(|(_, t)| t).collect();
        let replica_vars: Vec<Tensor> = trainable(&r).into_iter().map(|(_, t)| t).collect();
        assert_eq!(model_vars.len(), replica_vars.len());
        let side = if threads >= 2 {
            let (jobs_tx, jobs_rx) = mpsc::channel::<Job>();
            let (lat_tx, lat_rx) = mpsc::channel();
            let (done_tx, done_rx) = mpsc::channel();
            let per_half = (threads / 2) as i32;
            let handle = std::thread::spawn(move || {
                tch::set_num_threads(per_half);
                let mut half = Half { pending: None };
                for job in jobs_rx {
                    match job {
                        Job::Latents(g, pos, force) => {
                            if lat_tx.send(half.latents(&r, &g, &pos, &force)).is_err() {
                                break;
                            }
                        }
                        Job::Backward(grad) => {
                            half.backward(&grad);
                            if done_tx.send(()).is_err() {
                                break;
                            }
                        }
                    }
                }
            });
            Side::Thread {
                jobs: Some(jobs_tx),
                latents: lat_rx,
                done: done_rx,
                handle: Some(handle),
            }
        } else {
            Side::Inline {
                replica: Box::new(r),
                half: Half { pending: None },
            }
        };
        SplitStep {
            side,
            model_vars,
            replica_vars,
            own: Half { pending: None },
        }
    }

    /// One training step on the batch of `units` (at least two), for a model with the force at
    /// the decoder: the loss of [`GraspNet::noisy_loss_shared`] on [`Dataset::batch_shared`]'s
    /// batch, back-propagated into the model's gradients, then Adam's step. Returns the loss and
    /// the batch's samples' object-node rows (as the plain step's `n`).
    pub fn step(
        &mut self,
        model: &GraspNet,
        data: &Dataset,
        units: &[&[Sample]],
        sets: Option<&ContrastSets>,
        opt: &mut Adam,
    ) -> (Tensor, f64) {
        assert!(units.len() >= 2, "a split step needs two graphs");
        let (g, pos, graph_of, force, t) = data.batch_shared(units);
        let (pos, t) = model.shared_noise(&g, &pos, &graph_of, &t);
        let rows: Vec<usize> = units.iter().map(|u| u[0].0).collect();
        // the processor does not read the force: any value per graph
        let (h_a, h_b) = self.latents(model, data, &rows, &pos, &g.contact_count.ones_like());
        let h = Tensor::cat(&[&h_a, &h_b], 0);
        let out = model.decode_shared(&g, &h, &pos, &graph_of, &force);
        let loss = model.shared_loss(&g, &out, &graph_of, &t, sets);
        self.backward_and_step(&loss, &h_a, &h_b, opt);
        (loss.detach(), t.size()[0] as f64)
    }

    /// One training step on the batch of `samples` (at least two), for a model without the
    /// force at the decoder: the loss of [`GraspNet::noisy_loss`] on [`Dataset::batch`]'s batch,
    /// as [`SplitStep::step`]. Returns the loss and the batch's object nodes.
    pub fn step_plain(
        &mut self,
        model: &GraspNet,
        data: &Dataset,
        samples: &[Sample],
        sets: Option<&ContrastSets>,
        opt: &mut Adam,
    ) -> (Tensor, f64) {
        assert!(samples.len() >= 2, "a split step needs two graphs");
        let (g, pos, force, t) = data.batch(samples);
        let (pos, t) = model.plain_noise(&g, &pos, &t);
        let rows: Vec<usize> = samples.iter().map(|s| s.0).collect();
        let (h_a, h_b) = self.latents(model, data, &rows, &pos, &force);
        let h = Tensor::cat(&[&h_a, &h_b], 0);
        let out = model.decode_plain(&g, &h, &pos);
        let loss = model.plain_loss(&g, &out, &t, sets);
        self.backward_and_step(&loss, &h_a, &h_b, opt);
        (loss.detach(), g.n_object() as f64)
    }

    /// The latents of the union of the graphs of `rows` at `positions` (the union's) under
    /// `force` (one per graph), as two halves: the first half of the graphs on this thread, the
    /// second on the replica's; both leaves of the loss's autograd graph.
    fn latents(
        &mut self,
        model: &GraspNet,
        data: &Dataset,
        rows: &[usize],
        positions: &Tensor,
        force: &Tensor,
    ) -> (Tensor, Tensor) {
        let mid = rows.len() / 2;
        let half_of = |range: std::ops::Range<usize>| {
            let parts: Vec<&GraphInput> = rows[range].iter().map(|&r| &data.graphs[r]).collect();
            GraphInput::union(&parts)
        };
        let (g_a, g_b) = (half_of(0..mid), half_of(mid..rows.len()));
        let n_a = g_a.n_nodes();
        let pos_a = positions.narrow(0, 0, n_a);
        let pos_b = positions.narrow(0, n_a, g_b.n_nodes());
        let (ga, gb) = (g_a.n_graphs(), g_b.n_graphs());
        let (f_a, f_b) = (force.narrow(0, 0, ga), force.narrow(0, ga, gb));
        // the helper's half while this thread runs its own
        if let Side::Thread { jobs, .. } = &self.side {
            jobs.as_ref()
                .expect("the helper runs")
                .send(Job::Latents(
                    g_b.shallow_clone(),
                    pos_b.shallow_clone(),
                    f_b.copy(),
                ))
                .expect("the helper runs");
        }
        let h_a = self.own.latents(model, &g_a, &pos_a, &f_a);
        let h_b = match &mut self.side {
            Side::Thread { latents, .. } => latents.recv().expect("the helper runs"),
            Side::Inline { replica, half } => half.latents(replica, &g_b, &pos_b, &f_b),
        };
        (h_a.set_requires_grad(true), h_b.set_requires_grad(true))
    }

    /// Back-propagates `loss` to the latents `h_a`, `h_b` (and the decoder), then both halves at
    /// once, adds the replica's gradients to the model's and takes Adam's step.
    fn backward_and_step(&mut self, loss: &Tensor, h_a: &Tensor, h_b: &Tensor, opt: &mut Adam) {
        opt.zero_grad();
        for v in &mut self.replica_vars {
            v.zero_grad();
        }
        loss.backward();
        let (grad_a, grad_b) = (h_a.grad(), h_b.grad());
        match &mut self.side {
            Side::Thread { jobs, done, .. } => {
                jobs.as_ref()
                    .expect("the helper runs")
                    .send(Job::Backward(grad_b))
                    .expect("the helper runs");
                self.own.backward(&grad_a);
                done.recv().expect("the helper runs");
            }
            Side::Inline { half, .. } => {
                self.own.backward(&grad_a);
                half.backward(&grad_b);
            }
        }
        tch::no_grad(|| {
            for (m, r) in self.model_vars.iter().zip(&self.replica_vars) {
                let rg = r.grad();
                if !rg.defined() {
                    continue;
                }
                let mut mg = m.grad();
                if mg.defined() {
                    mg += &rg;
                } else {
                    // a variable the first half did not reach: Σ m·g back-propagates g into it
                    tch::with_grad(|| (m * &rg).sum(Kind::Float).backward());
                }
            }
        });
        opt.step();
    }
}

impl Drop for SplitStep {
    fn drop(&mut self) {
        if let Side::Thread { jobs, handle, .. } = &mut self.side {
            jobs.take();
            if let Some(h) = handle.take() {
                let _ = h.join();
            }
        }
    }
}
