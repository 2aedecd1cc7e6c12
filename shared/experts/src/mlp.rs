//! A two-hidden-layer ReLU network as a single candle operation with a
//! hand-written backward pass.
//!
//! Built from candle's own operations, one SAC update of 128-wide networks
//! took ~10 ms, of which the matrix products were ~1.5 ms: the rest went to
//! allocating, broadcasting and reducing tensors node by node
//! (docs/design.md). Here the forward pass and the backward pass are each three
//! to seven calls of the same `gemm` kernels candle uses, over one flat
//! parameter vector `[w0, b0, w1, b1, w2, b2]` (row-major `w: [in, out]`).

use candle_core::{CpuStorage, CustomOp2, Device, Layout, Shape, Tensor, Var};

use pd_numerics::kernels::{column_sums, contiguous_f32, matmul, needs_grad};
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// The layer widths: input, hidden, hidden, output.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct MlpDims([usize; 4]);

impl MlpDims {
    /// (weight offset, bias offset, inputs, outputs) of each layer.
    fn layers(self) -> [(usize, usize, usize, usize); 3] {
        let mut offset = 0;
        [0, 1, 2].map(|l| {
            let (inputs, outputs) = (self.0[l], self.0[l + 1]);
            let w = offset;
            offset += inputs * outputs + outputs;
            (w, w + inputs * outputs, inputs, outputs)
        })
    }

    fn num_params(self) -> usize {
        let (_, b, _, outputs) = self.layers()[2];
        b + outputs
    }

    /// The shapes of the six parameter pieces, in order.
    pub(crate) fn piece_shapes(self) -> Vec<Vec<usize>> {
        self.layers()
            .iter()
            .flat_map(|&(_, _, i, o)| [vec![i, o], vec![o]])
            .collect()
    }
}

/// Whether a forward pass records the graph for a backward pass through the
/// network's parameters. Targets, acting and the critics inside the actor's
/// loss use constant parameters: their gradient is never wanted.
#[derive(Clone, Copy, PartialEq)]
pub(crate) enum Grad {
    Track,
    Constant,
}

/// The network: its widths and its parameters as one variable.
pub(crate) struct Mlp {
    pub(crate) dims: MlpDims,
    pub(crate) theta: Var,
}

impl Mlp {
    /// Initialised like PyTorch's `nn.Linear`: U(−1/√in, 1/√in).
    pub(crate) fn new(
        inputs: usize,
        hidden: usize,
        outputs: usize,
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<Mlp> {
        let dims = MlpDims([inputs, hidden, hidden, outputs]);
        let mut theta = Vec::with_capacity(dims.num_params());
        for (_, _, i, o) in dims.layers() {
            let bound = 1.0 / (i as f64).sqrt();
            theta.extend((0..i * o + o).map(|_| rng.random_range(-bound..bound) as f32));
        }
        Ok(Mlp {
            dims,
            theta: Var::from_vec(theta, dims.num_params(), &Device::Cpu)?,
        })
    }

    pub(crate) fn copy(&self) -> candle_core::Result<Mlp> {
        Ok(Mlp {
            dims: self.dims,
            theta: Var::from_tensor(&self.theta.as_detached_tensor().copy()?)?,
        })
    }

    /// `x: [n, in]` to `[n, out]` (gradients reach `x` either way).
    pub(crate) fn forward(&self, x: &Tensor, grad: Grad) -> candle_core::Result<Tensor> {
        let theta = match grad {
            Grad::Track => self.theta.as_tensor().clone(),
            Grad::Constant => self.theta.as_detached_tensor(),
        };
        x.contiguous()?.apply_op2(&theta, MlpOp { dims: self.dims })
    }

    /// The parameters as the six pieces `w0, b0, w1, b1, w2, b2`.
    pub(crate) fn pieces(&self) -> candle_core::Result<Vec<Tensor>> {
        let theta = self.theta.as_detached_tensor();
        let mut pieces = Vec::new();
        for (w, b, i, o) in self.dims.layers() {
            pieces.push(theta.narrow(0, w, i * o)?.reshape((i, o))?);
            pieces.push(theta.narrow(0, b, o)?);
        }
        Ok(pieces)
    }

    /// Sets the parameters from the six pieces' values, in order.
    pub(crate) fn set_pieces(&self, pieces: &[Vec<f32>]) -> candle_core::Result<()> {
        let flat: Vec<f32> = pieces.concat();
        if flat.len() != self.dims.num_params() {
            candle_core::bail!(
                "{} parameter values for a network of {}",
                flat.len(),
                self.dims.num_params()
            );
        }
        self.theta.set(&Tensor::from_vec(
            flat,
            self.dims.num_params(),
            &Device::Cpu,
        )?)
    }
}

struct MlpOp {
    dims: MlpDims,
}

/// `x · w + b` for each of the `n` rows of `x`, then ReLU if `relu`.
fn dense(
    x: &[f32],
    theta: &[f32],
    (w, b, i, o): (usize, usize, usize, usize),
    n: usize,
    relu: bool,
) -> Vec<f32> {
    let bias = &theta[b..b + o];
    let mut out = vec![0.0; n * o];
    out.chunks_exact_mut(o)
        .for_each(|row| row.copy_from_slice(bias));
    matmul(
        &mut out,
        x,
        &theta[w..w + i * o],
        n,
        i,
        o,
        false,
        false,
        true,
    );
    if relu {
        out.iter_mut().for_each(|v| *v = v.max(0.0));
    }
    out
}

impl CustomOp2 for MlpOp {
    fn name(&self) -> &'static str {
        "relu-mlp"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (x, theta) = (contiguous_f32(s1, l1)?, contiguous_f32(s2, l2)?);
        let [inputs, _, _, outputs] = self.dims.0;
        let (n, width) = l1.shape().dims2()?;
        if width != inputs || theta.len() != self.dims.num_params() {
            candle_core::bail!(
                "MLP of {:?} given input [{n}, {width}] and {} parameters",
                self.dims.0,
                theta.len()
            );
        }
        let [l0, l1, l2] = self.dims.layers();
        let h1 = dense(x, theta, l0, n, true);
        let h2 = dense(&h1, theta, l1, n, true);
        Ok((
            CpuStorage::F32(dense(&h2, theta, l2, n, false)),
            Shape::from((n, outputs)),
        ))
    }

    fn bwd(
        &self,
        x: &Tensor,
        theta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (want_x, want_theta) = (needs_grad(x), needs_grad(theta));
        let (n, _) = x.dims2()?;
        let xs = x.flatten_all()?.to_vec1::<f32>()?;
        let ps = theta.to_vec1::<f32>()?;
        let g3 = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        let [l0, l1, l2] = self.dims.layers();
        // The activations are recomputed: cheaper than keeping them alive.
        let h1 = dense(&xs, &ps, l0, n, true);
        let h2 = dense(&h1, &ps, l1, n, true);
        let mut gp = if want_theta {
            vec![0.0; ps.len()]
        } else {
            Vec::new()
        };
        let mut layer_grad =
            |g: &[f32], input: &[f32], (w, b, i, o): (usize, usize, usize, usize)| {
                if want_theta {
                    matmul(&mut gp[w..w + i * o], input, g, i, n, o, true, false, false);
                    column_sums(g, n, o, &mut gp[b..b + o]);
                }
            };
        layer_grad(&g3, &h2, l2);
        let back = |g: &[f32], h: &[f32], (w, _, i, o): (usize, usize, usize, usize)| {
            let mut gh = vec![0.0; n * i];
            matmul(&mut gh, g, &ps[w..w + i * o], n, o, i, false, true, false);
            gh.iter_mut()
                .zip(h)
                .for_each(|(g, &h)| *g = if h > 0.0 { *g } else { 0.0 });
            gh
        };
        let g2 = back(&g3, &h2, l2);
        layer_grad(&g2, &h1, l1);
        let g1 = back(&g2, &h1, l1);
        layer_grad(&g1, &xs, l0);
        let gx = if want_x {
            let (w, _, i, o) = l0;
            let mut gx = vec![0.0; n * i];
            matmul(&mut gx, &g1, &ps[w..w + i * o], n, o, i, false, true, false);
            Some(Tensor::from_vec(gx, (n, i), &Device::Cpu)?)
        } else {
            None
        };
        let gtheta = if want_theta {
            Some(Tensor::from_vec(gp, ps.len(), &Device::Cpu)?)
        } else {
            None
        };
        Ok((gx, gtheta))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// The same network from candle's own operations, for reference.
    fn reference(mlp: &Mlp, x: &Tensor) -> candle_core::Result<Tensor> {
        let p = mlp.pieces()?;
        let theta = mlp.theta.as_tensor();
        let pieces: Vec<Tensor> = mlp
            .dims
            .layers()
            .iter()
            .flat_map(|&(w, b, i, o)| {
                [
                    theta.narrow(0, w, i * o).and_then(|t| t.reshape((i, o))),
                    theta.narrow(0, b, o),
                ]
            })
            .collect::<candle_core::Result<_>>()?;
        assert_eq!(p.len(), pieces.len());
        let h = x.matmul(&pieces[0])?.broadcast_add(&pieces[1])?.relu()?;
        let h = h.matmul(&pieces[2])?.broadcast_add(&pieces[3])?.relu()?;
        h.matmul(&pieces[4])?.broadcast_add(&pieces[5])
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f32 {
        (a - b)
            .unwrap()
            .abs()
            .unwrap()
            .flatten_all()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap()
    }

    #[test]
    fn forward_and_gradients_match_candles_own_operations() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mlp = Mlp::new(5, 7, 3, &mut rng).unwrap();
        let x = Var::from_vec(
            (0..20).map(|i| (i as f32 * 0.37).sin()).collect(),
            (4, 5),
            &Device::Cpu,
        )
        .unwrap();
        let weights = Tensor::from_vec(
            vec![
                0.3f32, -1.0, 2.0, 0.5, 1.5, -0.2, 0.7, 0.1, -0.4, 1.1, 0.9, -0.8,
            ],
            (4, 3),
            &Device::Cpu,
        )
        .unwrap();
        let ours = mlp.forward(&x, Grad::Track).unwrap();
        let theirs = reference(&mlp, &x).unwrap();
        assert!(max_diff(&ours, &theirs) < 1e-5);
        let g_ours = (ours * &weights)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        let g_theirs = (theirs * &weights)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for var in [mlp.theta.as_tensor(), x.as_tensor()] {
            let (a, b) = (g_ours.get(var).unwrap(), g_theirs.get(var).unwrap());
            assert!(
                max_diff(a, b) < 1e-5,
                "gradient differs by {}",
                max_diff(a, b)
            );
            assert!(
                a.abs()
                    .unwrap()
                    .sum_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
                    > 0.0
            );
        }
        let constant = mlp
            .forward(&x, Grad::Constant)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(
            constant.get(mlp.theta.as_tensor()).is_none(),
            "constant weights get no gradient"
        );
        assert!(
            constant.get(x.as_tensor()).is_some(),
            "the input still does"
        );
    }
}
