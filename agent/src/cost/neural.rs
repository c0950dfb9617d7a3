//! The learned cost of guided cost learning (paper App. C):
//! `c_θ(x, u) = ‖A f_θ(x) + b‖² + w_u ‖u‖²`, with `f_θ` a ReLU MLP.
//!
//! The parameters θ live in one flat `f64` vector ([`NeuralCostParams`]) so that Adam, the
//! checkpoint and the finite-difference tests all see the same thing. Two evaluators read it:
//! - burn tensors with autodiff ([`NeuralCostParams::to_tensors`], [`state_cost_tensor`]), for
//!   the IOC objective and its gradient;
//! - plain `f64` ([`NeuralCost`]), for the policy step: per time step the cost and its
//!   Gauss-Newton quadratization `l_xx = 2 Jᵀ AᵀA J`, `l_x = 2 Jᵀ Aᵀ r`, `r = A f(x) + b`,
//!   `J = ∂f/∂x = W_L D_{L−1} W_{L−1} ⋯ D_1 W_1` with `D_l` the ReLU masks. For a ReLU net `f`
//!   is piecewise linear, so `J` is exact almost everywhere and only the curvature of `f` (zero)
//!   is left out.
//!
//! # Layout of θ
//! For each layer `l` (hidden layers with ReLU, the last, the features, linear): `W_l`
//! `[out, in]` row-major, then `b_l` `[out]`; then `A` `[F, F]` and `b` `[F]` (F = features).

use burn::tensor::activation::relu;
use burn::tensor::{DType, Device, Tensor, TensorData};
use faer::{Mat, MatRef};
use nalgebra::{DMatrix, DVector};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use super::{Cost, CostDerivs, StepMut};
use crate::error::{Error, Result};
use crate::linalg::{fm, mm};

/// How θ starts.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CostInit {
    /// The paper's: `f_θ(x) = [x; 0]` exactly (first layer `[I; −I]`, later hidden layers
    /// identity, the features layer `[I, −I]`), `A` = identity, so `c_θ = ‖x‖² + w_u‖u‖²`.
    /// Units beyond the identity block get He-random weights, and `A`'s block from the spare
    /// features to the first dX outputs small random ones, so that every parameter gets a
    /// gradient from the first step (an all-zero padding would stay dead under ReLU).
    Identity,
    /// He-normal weights everywhere, zero biases, `A` = identity.
    Random,
}

/// Shape and fixed parts of the neural cost.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NeuralCostConfig {
    /// Hidden layer widths (ReLU), e.g. `[40, 40]`.
    pub hidden: Vec<usize>,
    /// Feature dimension F (the output of `f_θ`).
    pub features: usize,
    /// `w_u`, the fixed weight of `‖u‖²`.
    pub action_weight: f64,
    /// Initialization.
    pub init: CostInit,
}

impl Default for NeuralCostConfig {
    fn default() -> Self {
        NeuralCostConfig { hidden: vec![40, 40], features: 20, action_weight: 0.01, init: CostInit::Identity }
    }
}

impl NeuralCostConfig {
    /// The network for a task: the size its env suggests in the handshake (`network`, the
    /// metadata's `cost_network`: the paper's App. D sizes, e.g. 2×40 hidden and 20 features
    /// for 2D navigation, 2×24 and 100 for reaching, 2×52 and 100 for peg insertion), else
    /// 2 × 2·dX hidden and max(dX, 20) features (wide enough for the identity).
    pub fn for_task(network: Option<&gymwire_proto::CostNetwork>, dx: usize, action_weight: f64) -> Self {
        let (hidden, features) = match network {
            Some(n) => (n.hidden.clone(), n.features),
            None => (vec![2 * dx, 2 * dx], dx.max(20)),
        };
        NeuralCostConfig { hidden, features, action_weight, init: CostInit::Identity }
    }

    fn layer_sizes(&self, dx: usize) -> Vec<(usize, usize)> {
        let mut sizes = Vec::with_capacity(self.hidden.len() + 1);
        let mut fan_in = dx;
        for &h in self.hidden.iter().chain(std::iter::once(&self.features)) {
            sizes.push((h, fan_in));
            fan_in = h;
        }
        sizes
    }

    /// Checks the sizes against dX: nonzero, and wide enough for [`CostInit::Identity`].
    pub fn validate(&self, dx: usize) -> Result<()> {
        self.validate_sizes(dx)?;
        if self.init == CostInit::Identity && (self.features < dx || self.hidden.iter().any(|&h| h < 2 * dx)) {
            return Err(Error::InvalidArgument(format!(
                "the identity initialization needs every hidden layer ≥ 2·dX = {} and features ≥ dX = {dx}; \
                 got hidden = {:?}, features = {} (widen the layers or use init = \"random\")",
                2 * dx,
                self.hidden,
                self.features
            )));
        }
        Ok(())
    }

    fn validate_sizes(&self, dx: usize) -> Result<()> {
        if dx == 0 || self.features == 0 || self.hidden.contains(&0) {
            return Err(Error::InvalidArgument(format!(
                "neural cost sizes must be ≥ 1: dX = {dx}, hidden = {:?}, features = {}",
                self.hidden, self.features
            )));
        }
        if !(self.action_weight >= 0.0 && self.action_weight.is_finite()) {
            return Err(Error::InvalidArgument(format!(
                "cost action_weight must be finite and ≥ 0, got {}",
                self.action_weight
            )));
        }
        Ok(())
    }
}

/// θ: the flat parameter vector with its layout.
#[derive(Clone, Debug, PartialEq)]
pub struct NeuralCostParams {
    dx: usize,
    config: NeuralCostConfig,
    /// `(out, in)` per layer, features layer last.
    layers: Vec<(usize, usize)>,
    theta: Vec<f64>,
}

impl NeuralCostParams {
    /// θ initialized as `config.init` says, random parts drawn from `seed`.
    pub fn init(config: &NeuralCostConfig, dx: usize, seed: u64) -> Result<Self> {
        config.validate(dx)?;
        let mut p = Self::zeros(config, dx)?;
        let f = config.features;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut normal = move |std: f64| -> f64 {
            let z: f64 = StandardNormal.sample(&mut rng);
            std * z
        };
        let last = p.layers.len() - 1;
        for l in 0..p.layers.len() {
            let (out, inp) = p.layers[l];
            let he = (2.0 / inp as f64).sqrt();
            let (w, _) = p.layer_ranges(l);
            let w = &mut p.theta[w];
            for r in 0..out {
                for c in 0..inp {
                    w[r * inp + c] = match config.init {
                        CostInit::Random => normal(he),
                        CostInit::Identity if l == last => {
                            // Features: f_i = h_i − h_{dX+i} = relu(x_i) − relu(−x_i) = x_i.
                            if r < dx && c == r {
                                1.0
                            } else if r < dx && c == dx + r {
                                -1.0
                            } else {
                                0.0
                            }
                        }
                        CostInit::Identity if l == 0 && r < 2 * dx => {
                            if c == r % dx {
                                if r < dx { 1.0 } else { -1.0 }
                            } else {
                                0.0
                            }
                        }
                        CostInit::Identity if r < 2 * dx => f64::from(u8::from(c == r)),
                        CostInit::Identity => normal(he),
                    };
                }
            }
        }
        let (a, _) = p.a_b_ranges();
        let a = &mut p.theta[a];
        for r in 0..f {
            for c in 0..f {
                a[r * f + c] = if r == c {
                    1.0
                } else if config.init == CostInit::Identity && r < dx && c >= dx {
                    // Zero while the spare features are zero; couples them to the residual so
                    // that they learn.
                    normal(0.1 / (f as f64).sqrt())
                } else {
                    0.0
                };
            }
        }
        Ok(p)
    }

    /// Makes the cost read `(x − shift) ⊙ scale` instead of `x`: `c'(x) = c((x − shift) ⊙ scale)`,
    /// folded into the first layer (`W₁ ← W₁ diag(scale)`, `b₁ ← b₁ − W₁ diag(scale) shift`), so
    /// the layout, the Jacobians and the checkpoints stay as they are. Used at initialization,
    /// to start the identity cost on standardized states (see `gcl::algorithm::gcl::CostInput`).
    pub fn fold_input_affine(&mut self, shift: &[f64], scale: &[f64]) -> Result<()> {
        let dx = self.dx;
        if shift.len() != dx || scale.len() != dx {
            return Err(Error::dim("input shift and scale entries (dX each)", shift.len().min(scale.len()), dx));
        }
        crate::error::check_finite("input shift and scale", shift)?;
        crate::error::check_finite("input shift and scale", scale)?;
        let (out, inp) = self.layers[0];
        let (w, b) = self.layer_ranges(0);
        for r in 0..out {
            let mut moved = 0.0;
            for c in 0..inp {
                let v = &mut self.theta[w.start + r * inp + c];
                *v *= scale[c];
                moved += *v * shift[c];
            }
            self.theta[b.start + r] -= moved;
        }
        Ok(())
    }

    fn zeros(config: &NeuralCostConfig, dx: usize) -> Result<Self> {
        config.validate_sizes(dx)?;
        let layers = config.layer_sizes(dx);
        let f = config.features;
        let len = layers.iter().map(|(o, i)| o * i + o).sum::<usize>() + f * f + f;
        Ok(NeuralCostParams { dx, config: config.clone(), layers, theta: vec![0.0; len] })
    }

    /// θ from a saved vector; its length must match the layout of `config` for `dx`.
    pub fn from_theta(config: &NeuralCostConfig, dx: usize, theta: Vec<f64>) -> Result<Self> {
        let mut p = Self::zeros(config, dx)?;
        if theta.len() != p.theta.len() {
            return Err(Error::dim(
                format!("neural cost parameters for dX = {dx}, hidden = {:?}, F = {}", config.hidden, config.features),
                theta.len(),
                p.theta.len(),
            ));
        }
        crate::error::check_finite("neural cost parameters", &theta)?;
        p.theta = theta;
        Ok(p)
    }

    /// The flat θ.
    pub fn theta(&self) -> &[f64] {
        &self.theta
    }

    /// The flat θ, mutable (Adam writes here).
    pub fn theta_mut(&mut self) -> &mut [f64] {
        &mut self.theta
    }

    /// dX
    pub fn dx(&self) -> usize {
        self.dx
    }

    /// The configuration θ was laid out for.
    pub fn config(&self) -> &NeuralCostConfig {
        &self.config
    }

    fn layer_offset(&self, l: usize) -> usize {
        self.layers[..l].iter().map(|(o, i)| o * i + o).sum()
    }

    /// Ranges of `W_l` and `b_l` in θ.
    fn layer_ranges(&self, l: usize) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
        let (o, i) = self.layers[l];
        let s = self.layer_offset(l);
        (s..s + o * i, s + o * i..s + o * i + o)
    }

    /// Ranges of `A` and `b` in θ.
    fn a_b_ranges(&self) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
        let f = self.config.features;
        let s = self.layer_offset(self.layers.len());
        (s..s + f * f, s + f * f..s + f * f + f)
    }

    /// `f_θ(x)` `[F]` in plain f64 (reference and plots).
    pub fn features(&self, x: &[f64]) -> Vec<f64> {
        let mut h = x.to_vec();
        let last = self.layers.len() - 1;
        for l in 0..self.layers.len() {
            let (o, i) = self.layers[l];
            let (w, b) = self.layer_ranges(l);
            let (w, b) = (&self.theta[w], &self.theta[b]);
            h = (0..o)
                .map(|r| {
                    let z = b[r] + (0..i).map(|c| w[r * i + c] * h[c]).sum::<f64>();
                    if l < last { z.max(0.0) } else { z }
                })
                .collect();
        }
        h
    }

    /// The frozen cost for the policy step.
    pub fn cost(&self) -> NeuralCost {
        let mats: Vec<(DMatrix<f64>, DVector<f64>)> = (0..self.layers.len())
            .map(|l| {
                let (o, i) = self.layers[l];
                let (w, b) = self.layer_ranges(l);
                (DMatrix::from_row_slice(o, i, &self.theta[w]), DVector::from_column_slice(&self.theta[b]))
            })
            .collect();
        let f = self.config.features;
        let (a, b) = self.a_b_ranges();
        let a = DMatrix::from_row_slice(f, f, &self.theta[a]);
        let b = DVector::from_column_slice(&self.theta[b]);
        let (w_last, b_last) = mats.last().cloned().unwrap_or_else(|| (DMatrix::zeros(f, self.dx), DVector::zeros(f)));
        // r = A (W_L h + b_L) + b = P h + c0: one product per step instead of two.
        let p = &a * &w_last;
        let c0 = &a * &b_last + b;
        let hidden = mats[..mats.len() - 1].to_vec();
        NeuralCost { dx: self.dx, hidden, p, c0, action_weight: self.config.action_weight }
    }

    /// θ as burn tensors of `dtype` on `device`, each a leaf that requires grad when `device` is
    /// an autodiff device: `[(W_lᵀ [in, out], b_l [1, out])…, (Aᵀ [F, F], b [1, F])]`.
    pub fn to_tensors(&self, device: &Device, dtype: DType) -> Vec<(Tensor<2>, Tensor<2>)> {
        let leaf = |v: &[f64], shape: [usize; 2]| {
            let t = Tensor::<2>::from_data(TensorData::new(v.to_vec(), shape), (device, dtype));
            if device.is_autodiff() { t.require_grad() } else { t }
        };
        let mut out = Vec::with_capacity(self.layers.len() + 1);
        for l in 0..self.layers.len() {
            let (o, i) = self.layers[l];
            let (w, b) = self.layer_ranges(l);
            out.push((leaf(&transpose(&self.theta[w], o, i), [i, o]), leaf(&self.theta[b], [1, o])));
        }
        let f = self.config.features;
        let (a, b) = self.a_b_ranges();
        out.push((leaf(&transpose(&self.theta[a], f, f), [f, f]), leaf(&self.theta[b], [1, f])));
        out
    }

    /// The gradient of a scalar with respect to θ, in θ's layout, from the tensors
    /// [`to_tensors`](Self::to_tensors) made (a parameter the scalar does not depend on gets 0).
    pub fn gradient(&self, tensors: &[(Tensor<2>, Tensor<2>)], grads: &burn::tensor::Gradients) -> Result<Vec<f64>> {
        let mut g = vec![0.0; self.theta.len()];
        let read = |t: &Tensor<2>| -> Result<Option<Vec<f64>>> {
            match t.grad(grads) {
                None => Ok(None),
                Some(t) => t
                    .into_data()
                    .convert::<f64>()
                    .try_into_vec::<f64>()
                    .map(Some)
                    .map_err(|e| Error::InvalidArgument(format!("reading a burn gradient: {e:?}"))),
            }
        };
        let mut put = |range: std::ops::Range<usize>, t: &Tensor<2>, rows: usize, cols: usize, transposed: bool| {
            if let Some(v) = read(t)? {
                let dst = &mut g[range];
                if transposed {
                    dst.copy_from_slice(&transpose(&v, cols, rows));
                } else {
                    dst.copy_from_slice(&v);
                }
            }
            Ok::<(), Error>(())
        };
        for l in 0..self.layers.len() {
            let (o, i) = self.layers[l];
            let (w, b) = self.layer_ranges(l);
            put(w, &tensors[l].0, o, i, true)?;
            put(b, &tensors[l].1, 1, o, false)?;
        }
        let f = self.config.features;
        let (a, b) = self.a_b_ranges();
        put(a, &tensors[self.layers.len()].0, f, f, true)?;
        put(b, &tensors[self.layers.len()].1, 1, f, false)?;
        Ok(g)
    }
}

/// `[rows, cols]` row-major → `[cols, rows]` row-major.
fn transpose(v: &[f64], rows: usize, cols: usize) -> Vec<f64> {
    let mut t = vec![0.0; v.len()];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = v[r * cols + c];
        }
    }
    t
}

/// `‖A f_θ(x) + b‖²` per row of `x` `[rows, dX]` → `[rows]`, differentiable in the tensors of
/// [`NeuralCostParams::to_tensors`].
pub fn state_cost_tensor(params: &[(Tensor<2>, Tensor<2>)], x: Tensor<2>) -> Tensor<1> {
    let n = params.len();
    let mut h = x;
    for (w, b) in &params[..n.saturating_sub(2)] {
        h = relu(h.matmul(w.clone()) + b.clone());
    }
    // r = A (W_L h + b_L) + b = h (W_Lᵀ Aᵀ) + (b_Lᵀ Aᵀ + bᵀ): the [h_last, F]·[F, F] product
    // once per step instead of a [rows, F]·[F, F] one per row, which is most of the work for
    // the peg's F = 100. Autodiff carries the gradient to W_L, b_L and A alike.
    let r = match params {
        [.., (w, bl), (a, b)] => h.matmul(w.clone().matmul(a.clone())) + (bl.clone().matmul(a.clone()) + b.clone()),
        [(a, b)] => h.matmul(a.clone()) + b.clone(),
        [] => h,
    };
    r.square().sum_dim(1).squeeze_dim::<1>(1)
}

/// The neural cost frozen at one θ, as a [`Cost`] for the policy step.
#[derive(Clone, Debug)]
pub struct NeuralCost {
    dx: usize,
    /// Hidden layers `(W_l [out, in], b_l)`, ReLU after each.
    hidden: Vec<(DMatrix<f64>, DVector<f64>)>,
    /// `A W_L` `[F, h_last]`.
    p: DMatrix<f64>,
    /// `A b_L + b` `[F]`.
    c0: DVector<f64>,
    action_weight: f64,
}

/// Per-trajectory scratch, so the per-step work allocates nothing.
struct Scratch {
    /// Activations per hidden layer.
    h: Vec<DVector<f64>>,
    /// `∂h_l/∂x` per hidden layer `[out_l, dX]`.
    jh: Vec<DMatrix<f64>>,
    /// Residual `r` `[F]`.
    r: DVector<f64>,
    /// `∂r/∂x` `[F, dX]`.
    m: DMatrix<f64>,
    /// `l_xx` `[dX, dX]`, `l_x` `[dX]`.
    lxx: DMatrix<f64>,
    lx: DVector<f64>,
}

impl NeuralCost {
    fn scratch(&self) -> Scratch {
        let f = self.c0.len();
        Scratch {
            h: self.hidden.iter().map(|(w, _)| DVector::zeros(w.nrows())).collect(),
            jh: self.hidden.iter().map(|(w, _)| DMatrix::zeros(w.nrows(), self.dx)).collect(),
            r: DVector::zeros(f),
            m: DMatrix::zeros(f, self.dx),
            lxx: DMatrix::zeros(self.dx, self.dx),
            lx: DVector::zeros(self.dx),
        }
    }

    /// `(‖r‖², r, ∂r/∂x)` at `x` into `s`.
    fn residual(&self, x: &[f64], s: &mut Scratch) -> f64 {
        let xv = nalgebra::DVectorView::from_slice(x, self.dx);
        for l in 0..self.hidden.len() {
            let (w, b) = &self.hidden[l];
            let (done, rest) = s.h.split_at_mut(l);
            let (jdone, jrest) = s.jh.split_at_mut(l);
            let (h, jh) = (&mut rest[0], &mut jrest[0]);
            h.copy_from(b);
            if l == 0 {
                h.gemv(1.0, w, &xv, 1.0);
                jh.copy_from(w);
            } else {
                h.gemv(1.0, w, &done[l - 1], 1.0);
                jh.gemm(1.0, w, &jdone[l - 1], 0.0);
            }
            // ReLU and its mask D_l (the derivative at exactly 0 taken as 0, as burn's).
            for r in 0..h.len() {
                if h[r] <= 0.0 {
                    h[r] = 0.0;
                    jh.row_mut(r).fill(0.0);
                }
            }
        }
        s.r.copy_from(&self.c0);
        match (s.h.last(), s.jh.last()) {
            (Some(h), Some(jh)) => {
                s.r.gemv(1.0, &self.p, h, 1.0);
                s.m.gemm(1.0, &self.p, jh, 0.0);
            }
            _ => {
                s.r.gemv(1.0, &self.p, &xv, 1.0);
                s.m.copy_from(&self.p);
            }
        }
        s.r.norm_squared()
    }

    fn step_into(&self, x: &[f64], u: &[f64], s: &mut Scratch, out: &mut StepMut<'_>) {
        let rr = self.residual(x, s);
        let wu = self.action_weight;
        *out.l += rr + wu * u.iter().map(|v| v * v).sum::<f64>();
        s.lx.gemv_tr(2.0, &s.m, &s.r, 0.0);
        s.lxx.gemm_tr(2.0, &s.m, &s.m, 0.0);
        let dx = self.dx;
        for i in 0..dx {
            out.lx[i] += s.lx[i];
            for j in 0..dx {
                out.lxx[i * dx + j] += s.lxx[(i, j)];
            }
        }
        let du = u.len();
        for i in 0..du {
            out.lu[i] += 2.0 * wu * u[i];
            out.luu[i * du + i] += 2.0 * wu;
        }
    }

    /// `‖A f_θ(x) + b‖²`, the state part of the cost.
    pub fn state_cost(&self, x: &[f64]) -> f64 {
        let mut out = [0.0];
        self.state_costs_into(x, &mut out);
        out[0]
    }

    /// [`state_cost`](Self::state_cost) of each of the `out.len()` states in `states`
    /// (`[n, dX]`, row-major, e.g. a trajectory's `x_0 … x_{T−1}`), into `out`: values only, all
    /// rows through each layer as one product. The IOC's whole-set statistics evaluate every
    /// background state this way each iteration (240,000 states on Nav2D by iteration 15), where
    /// the per-state residual with its Jacobian took 10× longer.
    pub fn state_costs_into(&self, states: &[f64], out: &mut [f64]) {
        let n = out.len();
        assert_eq!(
            states.len(),
            n * self.dx,
            "state_costs_into: {} values for {n} states of {}",
            states.len(),
            self.dx
        );
        if n == 0 {
            return;
        }
        let mut h = MatRef::from_row_major_slice(states, n, self.dx).to_owned();
        for (w, b) in &self.hidden {
            let mut next = Mat::<f64>::zeros(n, w.nrows());
            mm(next.as_mut(), false, 1.0, h.as_ref(), fm(w).transpose());
            for (j, bj) in b.iter().enumerate() {
                for v in next.col_mut(j).iter_mut() {
                    *v = (*v + bj).max(0.0);
                }
            }
            h = next;
        }
        let mut r = Mat::<f64>::zeros(n, self.c0.len());
        mm(r.as_mut(), false, 1.0, h.as_ref(), fm(&self.p).transpose());
        out.fill(0.0);
        for (j, cj) in self.c0.iter().enumerate() {
            for (o, v) in out.iter_mut().zip(r.col(j).iter()) {
                let e = v + cj;
                *o += e * e;
            }
        }
    }

    /// `Σ_t` [`state_cost`](Self::state_cost)`(x_t)` over the `n` states in `states`.
    pub fn state_cost_sum(&self, states: &[f64], n: usize) -> f64 {
        let mut out = vec![0.0; n];
        self.state_costs_into(&states[..n * self.dx], &mut out);
        out.iter().sum()
    }

    /// `∂f/∂x`-based `∂r/∂x` `[F, dX]` at `x` (tests, plots).
    pub fn residual_jacobian(&self, x: &[f64]) -> DMatrix<f64> {
        let mut s = self.scratch();
        self.residual(x, &mut s);
        s.m
    }
}

impl Cost for NeuralCost {
    fn dims(&self) -> (Option<usize>, Option<usize>) {
        (Some(self.dx), None)
    }

    fn eval_step(&self, _t: usize, x: &[f64], u: &[f64], out: &mut StepMut<'_>) {
        self.step_into(x, u, &mut self.scratch(), out);
    }

    fn eval(&self, x: &[f64], u: &[f64], horizon: usize, dx: usize, du: usize) -> Result<CostDerivs> {
        self.check_trajectory(x, u, horizon, dx, du)?;
        let mut d = CostDerivs::zeros(horizon, dx, du);
        let mut s = self.scratch();
        for t in 0..horizon {
            self.step_into(&x[t * dx..(t + 1) * dx], &u[t * du..(t + 1) * du], &mut s, &mut d.step_mut(t));
        }
        d.check_finite()?;
        Ok(d)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn random_params(dx: usize, seed: u64) -> NeuralCostParams {
        let c = NeuralCostConfig { hidden: vec![7, 6], features: 5, action_weight: 0.3, init: CostInit::Random };
        let mut p = NeuralCostParams::init(&c, dx, seed).unwrap();
        // Nonzero biases, so that the ReLU masks differ from point to point.
        let mut rng = ChaCha8Rng::seed_from_u64(seed + 1);
        for v in p.theta_mut() {
            let z: f64 = StandardNormal.sample(&mut rng);
            *v += 0.3 * z;
        }
        p
    }

    #[test]
    fn batched_state_costs_equal_the_per_state_residual() {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let with_hidden = random_params(4, 3).cost();
        let c = NeuralCostConfig { hidden: vec![], features: 3, action_weight: 0.0, init: CostInit::Random };
        let linear = NeuralCostParams::init(&c, 4, 4).unwrap().cost();
        for cost in [with_hidden, linear] {
            let n = 37;
            let xs: Vec<f64> =
                (0..n * 4).map(|_| 2.0 * Distribution::<f64>::sample(&StandardNormal, &mut rng)).collect();
            let mut got = vec![0.0; n];
            cost.state_costs_into(&xs, &mut got);
            let mut s = cost.scratch();
            for (r, g) in got.iter().enumerate() {
                let want = cost.residual(&xs[r * 4..(r + 1) * 4], &mut s);
                assert!((g - want).abs() <= 1e-12 * want.abs().max(1.0), "state {r}: {g} vs {want}");
            }
            assert!((cost.state_cost_sum(&xs, n) - got.iter().sum::<f64>()).abs() < 1e-12);
            cost.state_costs_into(&[], &mut []);
        }
    }

    #[test]
    fn a_folded_input_affine_is_the_cost_of_the_transformed_state() {
        let c = NeuralCostConfig { hidden: vec![7, 6], features: 5, action_weight: 0.3, init: CostInit::Identity };
        let p = NeuralCostParams::init(&c, 3, 2).unwrap();
        let (shift, scale) = ([0.5, -1.0, 2.0], [10.0, 0.5, 3.0]);
        let mut q = p.clone();
        q.fold_input_affine(&shift, &scale).unwrap();
        for x in [[0.1, 0.2, 0.3], [-1.0, 4.0, 2.5], [0.5, -1.0, 2.0]] {
            let moved: Vec<f64> = (0..3).map(|i| (x[i] - shift[i]) * scale[i]).collect();
            let (a, b) = (q.cost().state_cost(&x), p.cost().state_cost(&moved));
            assert!((a - b).abs() < 1e-10 * (1.0 + b.abs()), "{a} vs {b}");
        }
        // The identity cost on standardized states: zero at the shift.
        assert!(q.cost().state_cost(&shift).abs() < 1e-12);
        assert!(q.fold_input_affine(&[0.0; 2], &scale).is_err());
        assert!(q.fold_input_affine(&shift, &[f64::NAN, 1.0, 1.0]).is_err());
    }

    #[test]
    fn identity_initialization_gives_f_of_x_equal_to_x() {
        let nav2d = gymwire_envs::registry().make("Nav2D-v0", None).unwrap().spec().clone();
        let nav2d = crate::cost::cost_network(&nav2d).unwrap();
        let hint = |hidden: usize, features| Some(gymwire_proto::CostNetwork { hidden: vec![hidden; 2], features });
        // Nav2D's published hint, the reacher's and the peg's (as their Python tasks publish
        // them), and none (the fallback for dX = 7).
        for (env, dx, network) in [
            ("Nav2D-v0", 4, nav2d),
            ("gymwire/Reacher3Link-v0", 10, hint(24, 100)),
            ("gymwire/PegInsertion-v0", 26, hint(52, 100)),
            ("no hint", 7, None),
        ] {
            let c = NeuralCostConfig::for_task(network.as_ref(), dx, 0.01);
            if let Some(n) = &network {
                assert_eq!((&c.hidden, c.features), (&n.hidden, n.features));
            } else {
                assert_eq!((c.hidden.clone(), c.features), (vec![14, 14], 20));
            }
            let p = NeuralCostParams::init(&c, dx, 3).unwrap();
            let x: Vec<f64> = (0..dx).map(|i| (i as f64 - 1.7) * 0.37).collect();
            let f = p.features(&x);
            assert_eq!(f.len(), c.features);
            for i in 0..c.features {
                let want = if i < dx { x[i] } else { 0.0 };
                assert!((f[i] - want).abs() < 1e-14, "{env}: f[{i}] = {} vs {want}", f[i]);
            }
            // c = ‖x‖² + w_u‖u‖² at the start.
            let cost = p.cost();
            let want = x.iter().map(|v| v * v).sum::<f64>();
            assert!((cost.state_cost(&x) - want).abs() < 1e-12);
            // The spare units are not dead: the hidden layer beyond [I; −I] is nonzero.
            if c.hidden[0] > 2 * dx {
                assert!(p.theta()[2 * dx * dx..c.hidden[0] * dx].iter().any(|v| *v != 0.0), "{env}");
            }
        }
    }

    #[test]
    fn identity_initialization_refuses_too_narrow_layers() {
        let c = NeuralCostConfig { hidden: vec![5], features: 4, action_weight: 0.0, init: CostInit::Identity };
        let e = NeuralCostParams::init(&c, 3, 0).unwrap_err().to_string();
        assert!(e.contains("2·dX = 6"), "{e}");
    }

    #[test]
    fn jacobian_and_derivatives_match_finite_differences() {
        let dx = 4;
        let p = random_params(dx, 7);
        let cost = p.cost();
        let x = [0.3, -0.8, 0.5, 0.1];
        let u = [0.4, -1.2];
        let h = 1e-6;
        let residual = |x: &[f64]| {
            // r = A f(x) + b from the reference features.
            let f = p.features(x);
            let (a, b) = p.a_b_ranges();
            let (a, b) = (&p.theta()[a], &p.theta()[b]);
            let nf = b.len();
            (0..nf).map(|r| b[r] + (0..nf).map(|c| a[r * nf + c] * f[c]).sum::<f64>()).collect::<Vec<f64>>()
        };
        let m = cost.residual_jacobian(&x);
        for j in 0..dx {
            let (mut xp, mut xm) = (x, x);
            xp[j] += h;
            xm[j] -= h;
            let (rp, rm) = (residual(&xp), residual(&xm));
            for i in 0..rp.len() {
                let fd = (rp[i] - rm[i]) / (2.0 * h);
                assert!((fd - m[(i, j)]).abs() < 1e-6, "∂r{i}/∂x{j}: {} vs fd {fd}", m[(i, j)]);
            }
        }
        let d = cost.eval(&x, &u, 1, dx, 2).unwrap();
        let c = |x: &[f64]| cost.state_cost(x) + 0.3 * (u[0] * u[0] + u[1] * u[1]);
        assert!((d.l[0] - c(&x)).abs() < 1e-12);
        for j in 0..dx {
            let (mut xp, mut xm) = (x, x);
            xp[j] += h;
            xm[j] -= h;
            let fd = (c(&xp) - c(&xm)) / (2.0 * h);
            assert!((fd - d.lx[j]).abs() < 1e-5, "l_x[{j}] {} vs fd {fd}", d.lx[j]);
        }
        // l_xx is the Gauss-Newton 2 MᵀM, l_u and l_uu the exact action terms.
        let gn = 2.0 * m.transpose() * &m;
        for i in 0..dx {
            for j in 0..dx {
                assert!((d.lxx[i * dx + j] - gn[(i, j)]).abs() < 1e-12);
            }
        }
        assert!((d.lu[1] - 2.0 * 0.3 * u[1]).abs() < 1e-12 && (d.luu[3] - 0.6).abs() < 1e-12 && d.luu[1] == 0.0);
    }

    #[test]
    fn burn_and_f64_evaluators_agree() {
        let dx = 4;
        let p = random_params(dx, 11);
        let device = Device::flex();
        let xs: Vec<f64> = (0..6 * dx).map(|i| ((i * 37 % 11) as f64 - 5.0) * 0.21).collect();
        let x = Tensor::<2>::from_data(TensorData::new(xs.clone(), [6, dx]), (&device, DType::F64));
        let got = state_cost_tensor(&p.to_tensors(&device, DType::F64), x)
            .into_data()
            .convert::<f64>()
            .try_into_vec::<f64>()
            .unwrap();
        let cost = p.cost();
        for r in 0..6 {
            let want = cost.state_cost(&xs[r * dx..(r + 1) * dx]);
            assert!((got[r] - want).abs() < 1e-10 * (1.0 + want.abs()), "row {r}: {} vs {want}", got[r]);
        }
    }

    #[test]
    fn from_theta_checks_the_length_and_values() {
        let c = NeuralCostConfig::default();
        let p = NeuralCostParams::init(&c, 4, 0).unwrap();
        assert_eq!(NeuralCostParams::from_theta(&c, 4, p.theta().to_vec()).unwrap(), p);
        assert!(NeuralCostParams::from_theta(&c, 4, vec![0.0; 3]).unwrap_err().to_string().contains("expected"));
        let mut bad = p.theta().to_vec();
        bad[5] = f64::NAN;
        assert!(NeuralCostParams::from_theta(&c, 4, bad).is_err());
    }
}
