//! Adam (Kingma & Ba, 2015) with its moments in tensors this crate holds, so that a checkpoint
//! can save them and a resumed run goes on exactly as an uninterrupted one (tch's `nn::Adam`
//! keeps them inside libtorch, where nothing can read or restore them).
//!
//! The update is libtorch's `torch::optim::Adam` without weight decay or AMSGrad, with its
//! defaults β₁ = 0.9, β₂ = 0.999, ε = 1e-8: per variable with a gradient g at its t-th step,
//! m ← β₁m + (1−β₁)g, v ← β₂v + (1−β₂)g², and
//! p ← p − lr/(1−β₁ᵗ) · m / (√v / √(1−β₂ᵗ) + ε).

use std::collections::HashMap;

use tch::{Kind, Tensor, nn};

/// Adam over the trainable variables of one `VarStore`, in the order of their names.
pub struct Adam {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    vars: Vec<(String, Tensor)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    steps: Vec<i64>,
}

/// The trainable variables of `vs` with their names, in the order of the names.
fn trainable(vs: &nn::VarStore) -> Vec<(String, Tensor)> {
    let mut vars: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .filter(|(_, t)| t.requires_grad())
        .collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

/// Prefixes of the tensors [`Adam::state`] names: first moment, second moment, step count.
const M: &str = "adam.m.";
const V: &str = "adam.v.";
const T: &str = "adam.t.";

impl Adam {
    /// Adam at learning rate `lr` over the trainable variables of `vs`, moments at zero.
    pub fn new(vs: &nn::VarStore, lr: f64) -> Self {
        let vars = trainable(vs);
        let zeros = |vars: &[(String, Tensor)]| {
            vars.iter()
                .map(|(_, t)| t.zeros_like().detach())
                .collect::<Vec<_>>()
        };
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            m: zeros(&vars),
            v: zeros(&vars),
            steps: vec![0; vars.len()],
            vars,
        }
    }

    /// Zeroes the gradients, back-propagates `loss` and takes one step.
    pub fn backward_step(&mut self, loss: &Tensor) {
        self.zero_grad();
        loss.backward();
        self.step();
    }

    /// Zeroes the gradients the variables hold.
    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.vars {
            p.zero_grad();
        }
    }

    /// One step on the gradients the variables hold (a variable without one is left alone).
    pub fn step(&mut self) {
        let (b1, b2) = (self.beta1, self.beta2);
        tch::no_grad(|| {
            for (i, (_, p)) in self.vars.iter_mut().enumerate() {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                self.steps[i] += 1;
                let t = self.steps[i] as i32;
                let bc1 = 1.0 - b1.powi(t);
                let bc2 = 1.0 - b2.powi(t);
                let m = &mut self.m[i];
                let _ = m.g_mul_scalar_(b1);
                let _ = m.g_add_(&(&g * (1.0 - b1)));
                let v = &mut self.v[i];
                let _ = v.g_mul_scalar_(b2);
                let _ = v.g_add_(&(&g * &g * (1.0 - b2)));
                let denom = v.sqrt() / bc2.sqrt() + self.eps;
                let _ = p.g_sub_(&(&*m / &denom * (self.lr / bc1)));
            }
        });
    }

    /// The moments and step counts as named tensors, for a checkpoint.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::with_capacity(3 * self.vars.len());
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.push((format!("{M}{name}"), self.m[i].shallow_clone()));
            out.push((format!("{V}{name}"), self.v[i].shallow_clone()));
            out.push((
                format!("{T}{name}"),
                Tensor::from_slice(&[self.steps[i]]).to_kind(Kind::Int64),
            ));
        }
        out
    }

    /// Restores what [`Adam::state`] saved; every variable must be there with its shape.
    pub fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String> {
        let device = self.vars.first().map(|(_, t)| t.device());
        for (i, (name, p)) in self.vars.iter().enumerate() {
            let get = |prefix: &str| {
                saved
                    .get(&format!("{prefix}{name}"))
                    .ok_or_else(|| format!("no optimiser state for variable '{name}'"))
            };
            let (m, v, t) = (get(M)?, get(V)?, get(T)?);
            if m.size() != p.size() || v.size() != p.size() {
                return Err(format!(
                    "optimiser state of '{name}' has shape {:?}, the variable {:?}",
                    m.size(),
                    p.size()
                ));
            }
            let device = device.expect("a variable exists");
            self.m[i] = m.to_device(device).to_kind(p.kind()).detach();
            self.v[i] = v.to_device(device).to_kind(p.kind()).detach();
            self.steps[i] = t.int64_value(&[0]);
        }
        Ok(())
    }
}

/// An exponential moving average of the trainable variables of one `VarStore` (Polyak
/// averaging, as TensorFlow's `ExponentialMovingAverage` with `num_updates`): after each
/// optimiser step, a ← d·a + (1 − d)·p with d = min(decay, (1 + n)/(10 + n)) at the n-th update
/// (0-based), so the early averages follow the weights closely. Where a run ends at a learning
/// rate that leaves the last steps' weights noisy, their average over the last few hundred
/// steps fits closer than the last step's weights (README, "The demo").
pub struct WeightAverage {
    pub decay: f64,
    updates: i64,
    vars: Vec<(String, Tensor)>,
    avg: Vec<Tensor>,
}

/// Prefixes of the tensors [`WeightAverage::state`] names: the averages, the update count.
const AVG: &str = "average.";
const AVG_UPDATES: &str = "average_updates";

impl WeightAverage {
    /// The average of the trainable variables of `vs`, starting at their values.
    pub fn new(vs: &nn::VarStore, decay: f64) -> Self {
        let vars = trainable(vs);
        let avg = vars.iter().map(|(_, t)| t.detach().copy()).collect();
        WeightAverage {
            decay,
            updates: 0,
            vars,
            avg,
        }
    }

    /// Takes the variables' current values into the average.
    pub fn update(&mut self) {
        let n = self.updates as f64;
        let d = self.decay.min((1.0 + n) / (10.0 + n));
        tch::no_grad(|| {
            for ((_, p), a) in self.vars.iter().zip(&mut self.avg) {
                let _ = a.g_mul_scalar_(d);
                let _ = a.g_add_(&(p * (1.0 - d)));
            }
        });
        self.updates += 1;
    }

    /// Exchanges the variables' values with the average: the model then holds the averaged
    /// weights, and a second call puts the trained ones back.
    pub fn swap(&mut self) {
        tch::no_grad(|| {
            for ((_, p), a) in self.vars.iter_mut().zip(&mut self.avg) {
                let current = p.detach().copy();
                p.copy_(a);
                a.copy_(&current);
            }
        });
    }

    /// The averages and the update count as named tensors, for a checkpoint.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out: Vec<(String, Tensor)> = self
            .vars
            .iter()
            .zip(&self.avg)
            .map(|((name, _), a)| (format!("{AVG}{name}"), a.shallow_clone()))
            .collect();
        out.push((
            AVG_UPDATES.into(),
            Tensor::from_slice(&[self.updates]).to_kind(Kind::Int64),
        ));
        out
    }

    /// Restores what [`WeightAverage::state`] saved; every variable must be there with its shape.
    pub fn load_state(&mut self, saved: &HashMap<String, Tensor>) -> Result<(), String> {
        for ((name, p), a) in self.vars.iter().zip(&mut self.avg) {
            let s = saved
                .get(&format!("{AVG}{name}"))
                .ok_or_else(|| format!("no weight average for variable '{name}'"))?;
            if s.size() != p.size() {
                return Err(format!(
                    "weight average of '{name}' has shape {:?}, the variable {:?}",
                    s.size(),
                    p.size()
                ));
            }
            *a = s.to_device(p.device()).to_kind(p.kind()).detach().copy();
        }
        self.updates = saved
            .get(AVG_UPDATES)
            .ok_or("no weight average update count")?
            .int64_value(&[0]);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, nn::Module, nn::OptimizerConfig};

    fn net(vs: &nn::VarStore) -> impl Module + use<> {
        let p = vs.root();
        nn::seq()
            .add(nn::linear(&p / "a", 3, 8, Default::default()))
            .add_fn(|x| x.tanh())
            .add(nn::linear(&p / "b", 8, 2, Default::default()))
    }

    /// A new store holding a copy of `from`'s weights, and the network on it.
    fn copy_of(from: &nn::VarStore) -> (nn::VarStore, impl Module + use<>) {
        let mut vs = nn::VarStore::new(Device::Cpu);
        let f = net(&vs);
        vs.copy(from).unwrap();
        (vs, f)
    }

    fn loss(f: &impl Module, x: &Tensor, y: &Tensor) -> Tensor {
        (f.forward(x) - y).square().mean(Kind::Float)
    }

    #[test]
    fn the_weight_average_follows_its_formula_swaps_and_restores() {
        tch::manual_seed(7);
        let x = Tensor::randn([16, 3], (Kind::Float, Device::Cpu));
        let y = Tensor::randn([16, 2], (Kind::Float, Device::Cpu));
        let vs = nn::VarStore::new(Device::Cpu);
        let f = net(&vs);
        let name = "b.bias";
        let value = |vs: &nn::VarStore| Vec::<f32>::try_from(&vs.variables()[name]).unwrap();
        let mut adam = Adam::new(&vs, 1e-2);
        let mut avg = WeightAverage::new(&vs, 0.5);
        // the average by hand: a₀ = p₀, then a ← d·a + (1 − d)·p, d = min(0.5, (1 + n)/(10 + n))
        let mut expect: Vec<f64> = value(&vs).iter().map(|&v| v as f64).collect();
        for n in 0..12 {
            adam.backward_step(&loss(&f, &x, &y));
            avg.update();
            let d = 0.5f64.min((1.0 + n as f64) / (10.0 + n as f64));
            for (e, p) in expect.iter_mut().zip(value(&vs)) {
                *e = d * *e + (1.0 - d) * p as f64;
            }
        }
        let trained = value(&vs);
        avg.swap();
        let averaged = value(&vs);
        for (a, e) in averaged.iter().zip(&expect) {
            assert!((*a as f64 - e).abs() < 1e-6, "average {a}, by hand {e}");
        }
        assert_ne!(
            averaged, trained,
            "the average is not the last step's weights"
        );
        avg.swap();
        assert_eq!(
            value(&vs),
            trained,
            "a second swap puts the trained weights back"
        );
        // a restored average goes on as the uninterrupted one
        let saved: HashMap<String, Tensor> = avg
            .state()
            .into_iter()
            .map(|(k, t)| (k, t.copy()))
            .collect();
        let (vs2, _) = copy_of(&vs);
        let mut restored = WeightAverage::new(&vs2, 0.5);
        restored.load_state(&saved).unwrap();
        avg.update();
        restored.update();
        avg.swap();
        restored.swap();
        assert_eq!(value(&vs), value(&vs2));
        let mut bad = saved;
        bad.remove(&format!("{AVG}a.weight"));
        let e = WeightAverage::new(&vs2, 0.5).load_state(&bad).unwrap_err();
        assert!(e.contains("a.weight"), "{e}");
    }

    #[test]
    fn steps_as_libtorchs_adam_does() {
        tch::manual_seed(5);
        let x = Tensor::randn([32, 3], (Kind::Float, Device::Cpu));
        let y = Tensor::randn([32, 2], (Kind::Float, Device::Cpu));
        let vs_a = nn::VarStore::new(Device::Cpu);
        let f_a = net(&vs_a);
        let (vs_b, f_b) = copy_of(&vs_a);
        let mut ours = Adam::new(&vs_a, 1e-2);
        let mut theirs = nn::Adam::default().build(&vs_b, 1e-2).unwrap();
        for step in 0..50 {
            if step == 25 {
                ours.lr = 3e-3;
                theirs.set_lr(3e-3);
            }
            ours.backward_step(&loss(&f_a, &x, &y));
            theirs.backward_step(&loss(&f_b, &x, &y));
        }
        let (a, b) = (vs_a.variables(), vs_b.variables());
        for (name, ta) in &a {
            let tb = &b[name];
            let diff = (ta - tb).abs().max().double_value(&[]);
            let scale = tb.abs().max().double_value(&[]);
            assert!(
                diff <= 1e-5 * scale,
                "{name}: differs by {diff} (scale {scale})"
            );
        }
    }

    #[test]
    fn a_restored_optimiser_continues_as_the_uninterrupted_one() {
        tch::manual_seed(6);
        let x = Tensor::randn([16, 3], (Kind::Float, Device::Cpu));
        let y = Tensor::randn([16, 2], (Kind::Float, Device::Cpu));
        let vs = nn::VarStore::new(Device::Cpu);
        let f = net(&vs);
        let (start, _) = copy_of(&vs);
        // uninterrupted: 20 steps
        let mut adam = Adam::new(&vs, 1e-2);
        for _ in 0..20 {
            adam.backward_step(&loss(&f, &x, &y));
        }
        // interrupted after 8 steps: a new model and optimiser from the saved weights and state
        let (vs2, f2) = copy_of(&start);
        let mut first = Adam::new(&vs2, 1e-2);
        for _ in 0..8 {
            first.backward_step(&loss(&f2, &x, &y));
        }
        let saved: HashMap<String, Tensor> = first
            .state()
            .into_iter()
            .map(|(k, t)| (k, t.copy()))
            .collect();
        let (vs3, f3) = copy_of(&vs2);
        let mut resumed = Adam::new(&vs3, 1e-2);
        resumed.load_state(&saved).unwrap();
        for _ in 8..20 {
            resumed.backward_step(&loss(&f3, &x, &y));
        }
        for (name, t) in vs.variables() {
            let r = &vs3.variables()[&name];
            assert!(t.equal(r), "{name} differs after resuming");
        }
        // and a fresh optimiser (moments at zero) does not
        let (vs4, f4) = copy_of(&vs2);
        let mut fresh = Adam::new(&vs4, 1e-2);
        for _ in 8..20 {
            fresh.backward_step(&loss(&f4, &x, &y));
        }
        assert!(
            vs.variables()
                .iter()
                .any(|(n, t)| !t.equal(&vs4.variables()[n])),
            "restarting the moments changes the result"
        );
        let mut bad = saved;
        bad.remove(&format!("{M}a.weight"));
        assert!(
            Adam::new(&vs4, 1e-2)
                .load_state(&bad)
                .unwrap_err()
                .contains("a.weight")
        );
    }
}
