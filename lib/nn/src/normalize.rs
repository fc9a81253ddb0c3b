//! Mean/std normalisers for every input and output (the authors' `normalization.py`): statistics
//! accumulated in one pre-pass over the training split, std = `sqrt(E[x²] − E[x]²)` floored at
//! 1e-8, then frozen and saved with the model (`normalizers.safetensors`).

use tch::{Device, Kind, Tensor, nn};

/// Floor of every standard deviation, so constant features do not divide by zero.
pub const STD_FLOOR: f64 = 1e-8;

/// Running sums of one feature set, in f64.
#[derive(Debug, Clone)]
pub struct Accumulator {
    sum: Vec<f64>,
    sum_sq: Vec<f64>,
    count: f64,
}

impl Accumulator {
    pub fn new(dim: i64) -> Self {
        Accumulator {
            sum: vec![0.0; dim as usize],
            sum_sq: vec![0.0; dim as usize],
            count: 0.0,
        }
    }

    /// Adds the rows of `x` ((n, dim)), each with weight `weight` (a row seen `weight` times).
    pub fn add(&mut self, x: &Tensor, weight: f64) {
        let n = x.size()[0];
        if n == 0 {
            return;
        }
        let x = x.detach().to_device(Device::Cpu).to_kind(Kind::Double);
        let s: Vec<f64> = Vec::try_from(x.sum_dim_intlist([0i64].as_slice(), false, Kind::Double))
            .expect("f64 sums");
        let q: Vec<f64> = Vec::try_from(x.square().sum_dim_intlist(
            [0i64].as_slice(),
            false,
            Kind::Double,
        ))
        .expect("f64 sums");
        for (a, b) in self.sum.iter_mut().zip(s) {
            *a += weight * b;
        }
        for (a, b) in self.sum_sq.iter_mut().zip(q) {
            *a += weight * b;
        }
        self.count += weight * n as f64;
    }

    /// (mean, std) per dimension; mean 0 and std 1 when nothing was seen.
    pub fn stats(&self) -> (Vec<f64>, Vec<f64>) {
        if self.count == 0.0 {
            return (vec![0.0; self.sum.len()], vec![1.0; self.sum.len()]);
        }
        let mean: Vec<f64> = self.sum.iter().map(|s| s / self.count).collect();
        let std = self
            .sum_sq
            .iter()
            .zip(&mean)
            .map(|(q, m)| (q / self.count - m * m).max(0.0).sqrt().max(STD_FLOOR))
            .collect();
        (mean, std)
    }
}

/// A frozen normaliser: `(x − mean) / std`.
#[derive(Debug)]
pub struct Normalizer {
    /// (dim,) float32.
    pub mean: Tensor,
    /// (dim,) float32, ≥ 1e-8.
    pub std: Tensor,
}

impl Normalizer {
    fn new(p: nn::Path, dim: i64) -> Self {
        Normalizer {
            mean: p.zeros_no_train("mean", &[dim]),
            std: p.ones_no_train("std", &[dim]),
        }
    }
    pub fn normalize(&self, x: &Tensor) -> Tensor {
        (x - &self.mean) / &self.std
    }
    pub fn denormalize(&self, x: &Tensor) -> Tensor {
        x * &self.std + &self.mean
    }
    /// Sets the statistics from an accumulator.
    pub fn set(&mut self, acc: &Accumulator) {
        self.set_with_floor(acc, STD_FLOOR);
    }

    /// [`Normalizer::set`] with each std floored at `floor` instead of [`STD_FLOOR`]: for inputs
    /// whose units give a smallest meaningful spread (a length below 0.1 mm on a mesh of
    /// millimetres), so that a feature constant over the training data, which then varies at
    /// inference, is not divided by 1e-8.
    pub fn set_with_floor(&mut self, acc: &Accumulator, floor: f64) {
        let (m, s) = acc.stats();
        let s: Vec<f64> = s.iter().map(|&v| v.max(floor)).collect();
        let m: Vec<f32> = m.iter().map(|&v| v as f32).collect();
        let s: Vec<f32> = s.iter().map(|&v| v as f32).collect();
        tch::no_grad(|| {
            self.mean
                .copy_(&Tensor::from_slice(&m).to_device(self.mean.device()));
            self.std
                .copy_(&Tensor::from_slice(&s).to_device(self.std.device()));
        });
    }
}

/// The four normalisers of the model, in their own var store (always float32, so reduced-precision
/// inference of the network does not round the statistics).
#[derive(Debug)]
pub struct Normalizers {
    pub vs: nn::VarStore,
    pub node: Normalizer,
    pub mesh_edge: Normalizer,
    pub contact_edge: Normalizer,
    /// `[stress, dx, dy, dz]` targets (stress after the optional log transform).
    pub output: Normalizer,
    /// The decoder's force input (with the force at the decoder only).
    pub force: Option<Normalizer>,
    /// The grasp descriptors of the global block (with them only).
    pub descriptor: Option<Normalizer>,
}

impl Normalizers {
    pub fn new(device: Device, node: i64, mesh_edge: i64, contact_edge: i64) -> Self {
        Self::with_extras(device, node, mesh_edge, contact_edge, false, 0)
    }

    /// [`Normalizers::new`], with a normaliser of the decoder's force input when `force` and one
    /// of `descriptors` grasp descriptors when that is above 0.
    pub fn with_extras(
        device: Device,
        node: i64,
        mesh_edge: i64,
        contact_edge: i64,
        force: bool,
        descriptors: i64,
    ) -> Self {
        let vs = nn::VarStore::new(device);
        let r = vs.root();
        Normalizers {
            node: Normalizer::new(&r / "node", node),
            mesh_edge: Normalizer::new(&r / "mesh_edge", mesh_edge),
            contact_edge: Normalizer::new(&r / "contact_edge", contact_edge),
            output: Normalizer::new(&r / "output", 4),
            force: force.then(|| Normalizer::new(&r / "force", 1)),
            descriptor: (descriptors > 0).then(|| Normalizer::new(&r / "descriptor", descriptors)),
            vs,
        }
    }
}

/// Accumulators matching [`Normalizers`].
#[derive(Debug, Clone)]
pub struct Accumulators {
    pub node: Accumulator,
    pub mesh_edge: Accumulator,
    pub contact_edge: Accumulator,
    pub output: Accumulator,
    /// The decoder's force input, one value per sample.
    pub force: Accumulator,
    /// The grasp descriptors, one row per sample.
    pub descriptor: Accumulator,
}

impl Accumulators {
    pub fn new(node: i64, mesh_edge: i64, contact_edge: i64) -> Self {
        Accumulators {
            node: Accumulator::new(node),
            mesh_edge: Accumulator::new(mesh_edge),
            contact_edge: Accumulator::new(contact_edge),
            output: Accumulator::new(4),
            force: Accumulator::new(1),
            descriptor: Accumulator::new(crate::features::DESCRIPTORS),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accumulator_matches_direct_statistics() {
        let x =
            Tensor::from_slice(&[1.0f32, 10.0, 2.0, 10.0, 3.0, 10.0, 6.0, 10.0]).reshape([4, 2]);
        let mut a = Accumulator::new(2);
        a.add(&x.narrow(0, 0, 2), 1.0);
        a.add(&x.narrow(0, 2, 2), 1.0);
        let (m, s) = a.stats();
        assert!((m[0] - 3.0).abs() < 1e-12 && (m[1] - 10.0).abs() < 1e-12);
        // population std of 1, 2, 3, 6
        assert!((s[0] - 3.5f64.sqrt()).abs() < 1e-12);
        assert_eq!(s[1], STD_FLOOR);
        let mut n = Normalizers::new(Device::Cpu, 2, 1, 1);
        n.node.set(&a);
        let y = n.node.normalize(&x);
        let back = n.node.denormalize(&y);
        assert!(f64::try_from((back - &x).abs().max()).unwrap() < 1e-5);
    }
}
