//! The GMM dynamics prior (GPS's `DynamicsPriorGMM`; Levine, Finn et al. 2016, App. A.3): a
//! mixture over `(x_t, u_t, x_{t+1})` of the most recent trajectories, queried per time step.

use nalgebra::{DMatrix, DVector};

use super::NiwPrior;
use super::gmm::{Gmm, GmmConfig};
use crate::error::{Error, Result};
use crate::sample::SampleSet;

/// Settings of the prior. Defaults are GPS's `DYN_PRIOR_GMM`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DynamicsPriorGmmConfig {
    /// Fewest points per cluster: K = max(2, min(max_clusters, ⌊points / this⌋)) (GPS: 20).
    pub min_samples_per_cluster: usize,
    /// Most clusters (GPS: 50).
    pub max_clusters: usize,
    /// Trajectories kept, newest first (GPS: 20; GPS's slicing keeps one fewer).
    pub max_samples: usize,
    /// Prior strength multiplying m and n0 (GPS: 1).
    pub strength: f64,
    /// EM settings.
    pub gmm: GmmConfig,
}

impl Default for DynamicsPriorGmmConfig {
    fn default() -> Self {
        DynamicsPriorGmmConfig {
            min_samples_per_cluster: 20,
            max_clusters: 50,
            max_samples: 20,
            strength: 1.0,
            gmm: GmmConfig::default(),
        }
    }
}

/// The prior: a buffer of recent trajectories and the GMM fitted to their transitions.
#[derive(Clone, Debug)]
pub struct DynamicsPriorGmm {
    config: DynamicsPriorGmmConfig,
    /// (dX, dU, T) of the buffered trajectories.
    dims: Option<(usize, usize, usize)>,
    /// Per trajectory: states `[T+1, dX]` and actions `[T, dU]`, oldest first.
    trajs: Vec<(Vec<f64>, Vec<f64>)>,
    gmm: Gmm,
}

impl DynamicsPriorGmm {
    /// An empty prior.
    pub fn new(config: DynamicsPriorGmmConfig) -> Self {
        DynamicsPriorGmm { config, dims: None, trajs: Vec::new(), gmm: Gmm::new() }
    }

    /// The fitted mixture.
    pub fn gmm(&self) -> &Gmm {
        &self.gmm
    }

    /// The settings.
    pub fn config(&self) -> DynamicsPriorGmmConfig {
        self.config
    }

    /// A prior holding the trajectories of `buffer` (oldest first, at most `max_samples` of
    /// them kept, the newest) and an already fitted `gmm`, as [`update`](Self::update) would
    /// have left it: the next update warm-starts from `gmm`.
    pub fn from_parts(config: DynamicsPriorGmmConfig, buffer: &SampleSet, gmm: Gmm) -> Result<Self> {
        let d = 2 * buffer.dx() + buffer.du();
        if gmm.means().first().is_some_and(|m| m.len() != d) {
            return Err(Error::dim("dynamics prior GMM dimension (2dX + dU)", gmm.means()[0].len(), d));
        }
        let mut p = DynamicsPriorGmm::new(config);
        p.dims = Some((buffer.dx(), buffer.du(), buffer.horizon()));
        let skip = buffer.len().saturating_sub(config.max_samples);
        for n in skip..buffer.len() {
            p.trajs.push((buffer.states(n).to_vec(), buffer.actions(n).to_vec()));
        }
        p.gmm = gmm;
        Ok(p)
    }

    /// The buffered trajectories as a sample set, oldest first.
    pub fn buffer(&self) -> Result<SampleSet> {
        let (dx, du, horizon) = self.dims.ok_or_else(|| {
            Error::InvalidArgument("the dynamics prior holds no trajectories yet; call update first".into())
        })?;
        let states = self.trajs.iter().flat_map(|(x, _)| x.iter().copied()).collect();
        let actions = self.trajs.iter().flat_map(|(_, u)| u.iter().copied()).collect();
        SampleSet::new(self.trajs.len(), horizon, dx, du, states, actions)
    }

    /// Every `(x_t, u_t, x_{t+1})` of the buffer as the rows of an `[M·T, 2dX + dU]` matrix,
    /// trajectory by trajectory (what the GMM is fitted to). Empty before the first update.
    pub fn data(&self) -> DMatrix<f64> {
        let Some((dx, du, horizon)) = self.dims else { return DMatrix::zeros(0, 0) };
        let d = 2 * dx + du;
        let npts = self.trajs.len() * horizon;
        let mut data = DMatrix::zeros(npts, d);
        for (k, (x, u)) in self.trajs.iter().enumerate() {
            for t in 0..horizon {
                let r = k * horizon + t;
                let row = x[t * dx..(t + 1) * dx]
                    .iter()
                    .chain(&u[t * du..(t + 1) * du])
                    .chain(&x[(t + 1) * dx..(t + 2) * dx]);
                for (j, v) in row.enumerate() {
                    data[(r, j)] = *v;
                }
            }
        }
        data
    }

    /// Number of buffered trajectories.
    pub fn num_trajectories(&self) -> usize {
        self.trajs.len()
    }

    /// Adds `samples` to the buffer, drops the oldest beyond `max_samples`, and refits the GMM
    /// (warm-started) on every `(x_t, u_t, x_{t+1})` of the buffer.
    pub fn update(&mut self, samples: &SampleSet) -> Result<()> {
        let dims = (samples.dx(), samples.du(), samples.horizon());
        if let Some(d) = self.dims
            && d != dims
        {
            return Err(Error::InvalidArgument(format!(
                "dynamics prior holds trajectories with (dX, dU, T) = {d:?}; new samples have {dims:?}"
            )));
        }
        if self.config.max_samples == 0 || self.config.min_samples_per_cluster == 0 {
            return Err(Error::InvalidArgument(
                "dynamics prior needs max_samples ≥ 1 and min_samples_per_cluster ≥ 1".into(),
            ));
        }
        self.dims = Some(dims);
        for n in 0..samples.len() {
            self.trajs.push((samples.states(n).to_vec(), samples.actions(n).to_vec()));
        }
        let excess = self.trajs.len().saturating_sub(self.config.max_samples);
        self.trajs.drain(..excess);

        let data = self.data();
        let npts = data.nrows();
        let k = (npts / self.config.min_samples_per_cluster).min(self.config.max_clusters).max(2);
        self.gmm.update(&data, k, &self.config.gmm)
    }

    /// GPS `eval`: the NIW prior for the rows of `pts` (`[N, 2dX + dU]`, this step's samples),
    /// with m and n0 scaled by the strength and Φ multiplied by m.
    pub fn eval(&self, dx: usize, du: usize, pts: &DMatrix<f64>) -> Result<NiwPrior> {
        if pts.ncols() != 2 * dx + du {
            return Err(Error::dim("dynamics prior query width (2dX + dU)", pts.ncols(), 2 * dx + du));
        }
        let mut p = self.gmm.inference(pts)?;
        p.n0 *= self.config.strength;
        p.m *= self.config.strength;
        p.phi *= p.m;
        Ok(p)
    }

    /// [`eval`](Self::eval) for each run of `group` consecutive rows of `pts` (one prior per
    /// time step of the dynamics fit), evaluated together.
    pub(crate) fn eval_groups(&self, dx: usize, du: usize, pts: &DMatrix<f64>, group: usize) -> Result<Vec<NiwPrior>> {
        if pts.ncols() != 2 * dx + du {
            return Err(Error::dim("dynamics prior query width (2dX + dU)", pts.ncols(), 2 * dx + du));
        }
        let mut ps = self.gmm.inference_groups(pts, group)?;
        for p in &mut ps {
            p.n0 *= self.config.strength;
            p.m *= self.config.strength;
            p.phi *= p.m;
        }
        Ok(ps)
    }

    /// GPS `initial_state`: NIW prior on x_0 from the buffered trajectories: mean and diagonal
    /// variance of their x_0, `m = n0 = dX · strength`, Φ multiplied by m.
    pub fn initial_state(&self) -> Result<NiwPrior> {
        let (dx, _, _) = self.dims.ok_or_else(|| {
            Error::InvalidArgument("the dynamics prior holds no trajectories yet; call update first".into())
        })?;
        let n = self.trajs.len() as f64;
        let mut mu0 = DVector::zeros(dx);
        for (x, _) in &self.trajs {
            mu0 += DVector::from_column_slice(&x[..dx]);
        }
        mu0 /= n;
        let m = dx as f64 * self.config.strength;
        let mut phi = DMatrix::zeros(dx, dx);
        for j in 0..dx {
            phi[(j, j)] = m * self.trajs.iter().map(|(x, _)| (x[j] - mu0[j]).powi(2)).sum::<f64>() / n;
        }
        Ok(NiwPrior { mu0, phi, m, n0: m })
    }
}
