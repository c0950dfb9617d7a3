//! The samples of one condition (GPS's `SampleList`): N trajectories of T steps.

use gymwire_proto::rollout::Trajectory;

use crate::error::{Error, Result};

/// N trajectories of T steps with their final states.
///
/// # Shapes
/// `states` `[N, T+1, dX]` (x_0 … x_T; GPS's X `[N, T, dX]` is the first T),
/// `actions` `[N, T, dU]` (applied: what the system received, so what the dynamics fit needs),
/// `commanded` `[N, T, dU]` (what the controller produced: what its density is evaluated on).
#[derive(Clone, Debug, PartialEq)]
pub struct SampleSet {
    n: usize,
    horizon: usize,
    dx: usize,
    du: usize,
    states: Vec<f64>,
    actions: Vec<f64>,
    commanded: Vec<f64>,
}

impl SampleSet {
    /// A sample set from flat row-major arrays; commanded actions equal the applied ones.
    pub fn new(n: usize, horizon: usize, dx: usize, du: usize, states: Vec<f64>, actions: Vec<f64>) -> Result<Self> {
        let commanded = actions.clone();
        Self::with_commanded(n, horizon, dx, du, states, actions, commanded)
    }

    /// As [`new`](Self::new), with separate commanded actions.
    pub fn with_commanded(
        n: usize,
        horizon: usize,
        dx: usize,
        du: usize,
        states: Vec<f64>,
        actions: Vec<f64>,
        commanded: Vec<f64>,
    ) -> Result<Self> {
        if n == 0 {
            return Err(Error::TooFewSamples { what: "a sample set".into(), got: 0, need: 1 });
        }
        if horizon == 0 || dx == 0 || du == 0 {
            return Err(Error::InvalidArgument(format!(
                "a sample set needs T, dX, dU ≥ 1, got T = {horizon}, dX = {dx}, dU = {du}"
            )));
        }
        let s = SampleSet { n, horizon, dx, du, states, actions, commanded };
        for (what, v, per) in [
            ("states", &s.states, (horizon + 1) * dx),
            ("actions", &s.actions, horizon * du),
            ("commanded actions", &s.commanded, horizon * du),
        ] {
            if v.len() != n * per {
                return Err(Error::dim(format!("sample {what} entries (N = {n} × {per})"), v.len(), n * per));
            }
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                let w = if what == "states" { dx } else { du };
                let (k, t, j) = (i / per, (i % per) / w, i % w);
                return Err(Error::NonFinite {
                    what: format!("sample {what}"),
                    at: format!("trajectory {k}, t = {t}, index {j}"),
                    value: v[i],
                });
            }
        }
        Ok(s)
    }

    /// Builds the set from rollouts; all must have the same length and dims and be finite.
    pub fn from_trajectories(trajs: &[Trajectory]) -> Result<Self> {
        let first = trajs.first().ok_or(Error::TooFewSamples { what: "a sample set".into(), got: 0, need: 1 })?;
        let (horizon, dx, du) = (first.length, first.dx, first.du);
        let mut states = Vec::with_capacity(trajs.len() * (horizon + 1) * dx);
        let mut actions = Vec::with_capacity(trajs.len() * horizon * du);
        let mut commanded = Vec::with_capacity(trajs.len() * horizon * du);
        for (i, tr) in trajs.iter().enumerate() {
            if tr.length != horizon {
                return Err(Error::dim(format!("trajectory {i} length"), tr.length, horizon));
            }
            if tr.dx != dx {
                return Err(Error::dim(format!("trajectory {i} dX"), tr.dx, dx));
            }
            if tr.du != du {
                return Err(Error::dim(format!("trajectory {i} dU"), tr.du, du));
            }
            for (what, v, want) in [
                ("states", &tr.states, (horizon + 1) * dx),
                ("applied_actions", &tr.applied_actions, horizon * du),
                ("commanded_actions", &tr.commanded_actions, horizon * du),
            ] {
                if v.len() != want {
                    return Err(Error::dim(format!("trajectory {i} {what} entries"), v.len(), want));
                }
            }
            states.extend_from_slice(&tr.states);
            actions.extend_from_slice(&tr.applied_actions);
            commanded.extend_from_slice(&tr.commanded_actions);
        }
        Self::with_commanded(trajs.len(), horizon, dx, du, states, actions, commanded)
    }

    /// The same trajectories with the commanded actions in place of the applied ones: for a
    /// model of what the controller asks for, clipping included (see `optimize::ActionModel`).
    pub fn commanded_as_applied(&self) -> SampleSet {
        SampleSet { actions: self.commanded.clone(), ..self.clone() }
    }

    /// N
    pub fn len(&self) -> usize {
        self.n
    }
    /// Always false: a sample set holds at least one trajectory.
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }
    /// T
    pub fn horizon(&self) -> usize {
        self.horizon
    }
    /// dX
    pub fn dx(&self) -> usize {
        self.dx
    }
    /// dU
    pub fn du(&self) -> usize {
        self.du
    }
    /// x_t of trajectory `n`, `t ≤ T`, `[dX]`.
    pub fn x(&self, n: usize, t: usize) -> &[f64] {
        let o = (n * (self.horizon + 1) + t) * self.dx;
        &self.states[o..o + self.dx]
    }
    /// Applied u_t of trajectory `n`, `t < T`, `[dU]`.
    pub fn u(&self, n: usize, t: usize) -> &[f64] {
        let o = (n * self.horizon + t) * self.du;
        &self.actions[o..o + self.du]
    }
    /// States of trajectory `n`, `[T+1, dX]`.
    pub fn states(&self, n: usize) -> &[f64] {
        let w = (self.horizon + 1) * self.dx;
        &self.states[n * w..(n + 1) * w]
    }
    /// Applied actions of trajectory `n`, `[T, dU]`.
    pub fn actions(&self, n: usize) -> &[f64] {
        let w = self.horizon * self.du;
        &self.actions[n * w..(n + 1) * w]
    }
    /// Commanded actions of trajectory `n`, `[T, dU]`.
    pub fn commanded(&self, n: usize) -> &[f64] {
        let w = self.horizon * self.du;
        &self.commanded[n * w..(n + 1) * w]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn traj(length: usize, dx: usize, du: usize, v: f64) -> Trajectory {
        Trajectory {
            length,
            dx,
            du,
            states: vec![v; (length + 1) * dx],
            commanded_actions: vec![v; length * du],
            applied_actions: vec![v; length * du],
            rewards: vec![0.0; length],
            noise: vec![0.0; length * du],
            ..Default::default()
        }
    }

    #[test]
    fn builds_from_trajectories_and_indexes() {
        let mut a = traj(3, 2, 1, 1.0);
        a.states[2] = 5.0; // x_1[0]
        a.applied_actions[2] = 7.0;
        let s = SampleSet::from_trajectories(&[a, traj(3, 2, 1, 2.0)]).unwrap();
        assert_eq!((s.len(), s.horizon(), s.dx(), s.du()), (2, 3, 2, 1));
        assert_eq!(s.x(0, 1), &[5.0, 1.0]);
        assert_eq!(s.u(0, 2), &[7.0]);
        assert_eq!(s.x(1, 3), &[2.0, 2.0]);
        // Commanded 9.0 was clipped to the applied 7.0; the commanded view swaps them.
        let mut b = traj(3, 2, 1, 1.0);
        b.applied_actions[2] = 7.0;
        b.commanded_actions[2] = 9.0;
        let s = SampleSet::from_trajectories(&[b]).unwrap();
        let c = s.commanded_as_applied();
        assert_eq!((s.u(0, 2), c.u(0, 2), c.commanded(0)[2]), (&[7.0][..], &[9.0][..], 9.0));
        assert_eq!(c.states(0), s.states(0));
    }

    #[test]
    fn mismatched_or_bad_trajectories_are_errors() {
        let e = SampleSet::from_trajectories(&[traj(3, 2, 1, 0.0), traj(2, 2, 1, 0.0)]).unwrap_err();
        assert_eq!(e.to_string(), "dimension mismatch: trajectory 1 length is 2, expected 3");
        let e = SampleSet::from_trajectories(&[traj(3, 2, 1, 0.0), traj(3, 3, 1, 0.0)]).unwrap_err();
        assert!(e.to_string().contains("trajectory 1 dX is 3, expected 2"), "{e}");
        let mut bad = traj(3, 2, 1, 0.0);
        bad.states[5] = f64::NAN;
        let e = SampleSet::from_trajectories(&[bad]).unwrap_err();
        assert!(e.to_string().contains("trajectory 0, t = 2, index 1"), "{e}");
        assert!(matches!(SampleSet::from_trajectories(&[]), Err(Error::TooFewSamples { .. })));
        let mut short = traj(3, 2, 1, 0.0);
        short.applied_actions.pop();
        assert!(matches!(SampleSet::from_trajectories(&[short]), Err(Error::Dim { .. })));
    }
}
