//! A simulated planar arm: n revolute joints about parallel axes, links as uniform rods, in a
//! vertical plane (gravity along −y) or a horizontal one, with viscous joint damping.
//!
//! Dynamics `M(q) q̈ + b(q, q̇) + D q̇ = τ`: the bias `b` (Coriolis, centrifugal, gravity) and the
//! columns of `M` come from recursive Newton–Euler in the plane, the step is RK4 on
//! `[q, q̇]`, and the 3-link default mirrors the reacher's proportions at human scale. Fault
//! injection (latency spikes, sensor noise, dropped torque writes) makes the control loop's
//! failure paths testable. Everything is in fixed-size arrays: a step never allocates.

use std::time::Duration;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::MAX_DOF;
use crate::driver::{Driver, JointState};
use crate::error::{Error, Result};

/// The arm's geometry and masses.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ArmModel {
    /// Link lengths, m (one per joint).
    pub lengths: Vec<f64>,
    /// Link masses, kg.
    pub masses: Vec<f64>,
    /// Viscous joint damping, N·m·s/rad.
    pub damping: Vec<f64>,
    /// Gravity along −y, m/s² (0: a horizontal arm).
    pub gravity: f64,
    /// Integration substeps per control period.
    pub substeps: usize,
}

impl Default for ArmModel {
    fn default() -> Self {
        ArmModel {
            lengths: vec![0.4, 0.35, 0.25],
            masses: vec![2.0, 1.5, 0.8],
            damping: vec![0.5, 0.4, 0.2],
            gravity: 9.81,
            substeps: 2,
        }
    }
}

impl ArmModel {
    /// Number of joints.
    pub fn dof(&self) -> usize {
        self.lengths.len()
    }

    /// Checks the sizes and signs.
    pub fn validate(&self) -> Result<()> {
        let n = self.dof();
        if n == 0 || n > MAX_DOF {
            return Err(Error::Config(format!("the arm needs 1..={MAX_DOF} links, got {n}")));
        }
        if self.masses.len() != n || self.damping.len() != n {
            return Err(Error::Config(format!(
                "lengths, masses and damping need one entry per link: {} / {} / {}",
                n,
                self.masses.len(),
                self.damping.len()
            )));
        }
        let bad = |v: &[f64], pos: bool| v.iter().any(|x| !x.is_finite() || if pos { *x <= 0.0 } else { *x < 0.0 });
        if bad(&self.lengths, true) || bad(&self.masses, true) || bad(&self.damping, false) {
            return Err(Error::Config("link lengths and masses must be > 0, damping ≥ 0, all finite".into()));
        }
        if !self.gravity.is_finite() || self.substeps == 0 {
            return Err(Error::Config("gravity must be finite and substeps ≥ 1".into()));
        }
        Ok(())
    }

    /// Joint torques `RNEA(q, q̇, q̈)`: what produces acceleration `qdd` at `(q, qd)`, with
    /// gravity if `with_gravity` (damping not included).
    pub fn inverse_dynamics(&self, q: &[f64], qd: &[f64], qdd: &[f64], with_gravity: bool, tau: &mut [f64]) {
        let n = self.dof();
        let cross = |a: [f64; 2], b: [f64; 2]| a[0] * b[1] - a[1] * b[0];
        let perp = |a: [f64; 2]| [-a[1], a[0]];
        // Forward: absolute angles, angular rates, and the acceleration of each joint origin.
        // Gravity enters as an upward acceleration of the base.
        let mut a_origin = [0.0, if with_gravity { self.gravity } else { 0.0 }];
        let (mut theta, mut omega, mut alpha) = (0.0, 0.0, 0.0);
        let mut link_alpha = [0.0; MAX_DOF];
        let mut r_link = [[0.0; 2]; MAX_DOF];
        let mut a_com = [[0.0; 2]; MAX_DOF];
        for i in 0..n {
            theta += q[i];
            omega += qd[i];
            alpha += qdd[i];
            let e = [theta.cos(), theta.sin()];
            let r = [self.lengths[i] * e[0], self.lengths[i] * e[1]];
            let rc = [0.5 * r[0], 0.5 * r[1]];
            let acc = |rr: [f64; 2]| {
                let p = perp(rr);
                [a_origin[0] + alpha * p[0] - omega * omega * rr[0], a_origin[1] + alpha * p[1] - omega * omega * rr[1]]
            };
            a_com[i] = acc(rc);
            a_origin = acc(r);
            link_alpha[i] = alpha;
            r_link[i] = r;
        }
        // Backward: force and moment each link takes from its parent, about the joint.
        let (mut f_next, mut n_next) = ([0.0, 0.0], 0.0);
        for i in (0..n).rev() {
            let m = self.masses[i];
            let inertia = m * self.lengths[i] * self.lengths[i] / 12.0;
            let fm = [m * a_com[i][0], m * a_com[i][1]];
            let rc = [0.5 * r_link[i][0], 0.5 * r_link[i][1]];
            let moment = n_next + cross(r_link[i], f_next) + cross(rc, fm) + inertia * link_alpha[i];
            f_next = [fm[0] + f_next[0], fm[1] + f_next[1]];
            n_next = moment;
            tau[i] = moment;
        }
    }

    /// The joint-space mass matrix, row-major `n × n` in `m`.
    pub fn mass_matrix(&self, q: &[f64], m: &mut [[f64; MAX_DOF]; MAX_DOF]) {
        let n = self.dof();
        let zero = [0.0; MAX_DOF];
        let mut col = [0.0; MAX_DOF];
        for j in 0..n {
            let mut e = [0.0; MAX_DOF];
            e[j] = 1.0;
            self.inverse_dynamics(q, &zero, &e, false, &mut col);
            for i in 0..n {
                m[i][j] = col[i];
            }
        }
    }

    /// `q̈` under torques `tau`: `M⁻¹ (τ − b − D q̇)`, by Cholesky.
    pub fn forward_dynamics(&self, q: &[f64], qd: &[f64], tau: &[f64], qdd: &mut [f64]) {
        let n = self.dof();
        let mut m = [[0.0; MAX_DOF]; MAX_DOF];
        self.mass_matrix(q, &mut m);
        let mut bias = [0.0; MAX_DOF];
        self.inverse_dynamics(q, qd, &[0.0; MAX_DOF], true, &mut bias);
        let mut rhs = [0.0; MAX_DOF];
        for i in 0..n {
            rhs[i] = tau[i] - bias[i] - self.damping[i] * qd[i];
        }
        solve_spd(&mut m, &mut rhs, n);
        qdd[..n].copy_from_slice(&rhs[..n]);
    }

    /// Kinetic plus potential energy (J), for the integrator's tests.
    pub fn energy(&self, q: &[f64], qd: &[f64]) -> f64 {
        let n = self.dof();
        let mut m = [[0.0; MAX_DOF]; MAX_DOF];
        self.mass_matrix(q, &mut m);
        let mut kinetic = 0.0;
        for i in 0..n {
            for j in 0..n {
                kinetic += 0.5 * qd[i] * m[i][j] * qd[j];
            }
        }
        let (mut theta, mut y) = (0.0, 0.0);
        let mut potential = 0.0;
        for i in 0..n {
            theta += q[i];
            potential += self.masses[i] * self.gravity * (y + 0.5 * self.lengths[i] * theta.sin());
            y += self.lengths[i] * theta.sin();
        }
        kinetic + potential
    }

    /// End-effector velocity `J(q) q̇` (m/s): link `i`'s tip moves with the sum of the joint rates
    /// up to it, perpendicular to the link.
    pub fn end_effector_velocity(&self, q: &[f64], qd: &[f64]) -> [f64; 2] {
        let (mut theta, mut rate, mut v) = (0.0, 0.0, [0.0, 0.0]);
        for i in 0..self.dof() {
            theta += q[i];
            rate += qd[i];
            v = [v[0] - self.lengths[i] * theta.sin() * rate, v[1] + self.lengths[i] * theta.cos() * rate];
        }
        v
    }

    /// End-effector position (m) in the base frame.
    pub fn end_effector(&self, q: &[f64]) -> [f64; 2] {
        let (mut theta, mut p) = (0.0, [0.0, 0.0]);
        for i in 0..self.dof() {
            theta += q[i];
            p = [p[0] + self.lengths[i] * theta.cos(), p[1] + self.lengths[i] * theta.sin()];
        }
        p
    }
}

/// Solves `a x = b` in place for symmetric positive definite `a` (its lower triangle is
/// overwritten with the Cholesky factor); `b` becomes `x`.
fn solve_spd(a: &mut [[f64; MAX_DOF]; MAX_DOF], b: &mut [f64; MAX_DOF], n: usize) {
    for j in 0..n {
        let mut d = a[j][j];
        for k in 0..j {
            d -= a[j][k] * a[j][k];
        }
        let d = d.max(1e-300).sqrt();
        a[j][j] = d;
        for i in j + 1..n {
            let mut s = a[i][j];
            for k in 0..j {
                s -= a[i][k] * a[j][k];
            }
            a[i][j] = s / d;
        }
    }
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= a[i][k] * b[k];
        }
        b[i] = s / a[i][i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= a[k][i] * b[k];
        }
        b[i] = s / a[i][i];
    }
}

/// Faults the simulated driver injects, for the loop's tests and for trying a setup.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Faults {
    /// Standard deviation of Gaussian noise added to the measured angles (rad).
    pub angle_noise: f64,
    /// Likewise for the measured velocities (rad/s).
    pub velocity_noise: f64,
    /// Probability that a read stalls for `latency_spike`.
    pub latency_probability: f64,
    /// How long a stalled read takes.
    pub latency_spike: Duration,
    /// Probability that a torque write is dropped (the previous torque stays applied).
    pub drop_probability: f64,
    /// Seed of the faults' random draws.
    pub seed: u64,
}

/// The simulated arm behind [`Driver`].
#[derive(Clone, Debug)]
pub struct SimArm {
    model: ArmModel,
    faults: Faults,
    q: [f64; MAX_DOF],
    qd: [f64; MAX_DOF],
    torque: [f64; MAX_DOF],
    rng: ChaCha8Rng,
    /// Torque writes dropped so far.
    pub dropped_writes: u64,
    /// Reads that stalled so far.
    pub stalled_reads: u64,
    /// The e-stop input, for tests of the hardware e-stop path.
    pub estop_input: bool,
}

impl SimArm {
    /// An arm at rest at `q0`.
    pub fn new(model: ArmModel, faults: Faults, q0: &[f64]) -> Result<SimArm> {
        model.validate()?;
        if q0.len() != model.dof() {
            return Err(Error::Config(format!("initial angles: {} entries for {} joints", q0.len(), model.dof())));
        }
        let mut q = [0.0; MAX_DOF];
        q[..q0.len()].copy_from_slice(q0);
        let rng = ChaCha8Rng::seed_from_u64(faults.seed);
        Ok(SimArm {
            model,
            faults,
            q,
            qd: [0.0; MAX_DOF],
            torque: [0.0; MAX_DOF],
            rng,
            dropped_writes: 0,
            stalled_reads: 0,
            estop_input: false,
        })
    }

    /// The model.
    pub fn model(&self) -> &ArmModel {
        &self.model
    }

    /// The true (noise-free) state.
    pub fn true_state(&self) -> JointState {
        JointState { q: self.q, qd: self.qd }
    }

    /// The torque being applied.
    pub fn applied_torque(&self) -> &[f64] {
        &self.torque[..self.model.dof()]
    }

    /// Integrates `dt` seconds under the applied torque (RK4 over `substeps`).
    pub fn advance(&mut self, dt: f64) {
        let n = self.model.dof();
        let h = dt / self.model.substeps as f64;
        let tau = self.torque;
        let f = |q: &[f64; MAX_DOF], qd: &[f64; MAX_DOF]| {
            let mut qdd = [0.0; MAX_DOF];
            self.model.forward_dynamics(q, qd, &tau, &mut qdd);
            qdd
        };
        for _ in 0..self.model.substeps {
            let (q0, v0) = (self.q, self.qd);
            let a1 = f(&q0, &v0);
            let mid = |s: f64, dq: &[f64; MAX_DOF], dv: &[f64; MAX_DOF]| {
                let (mut q, mut v) = (q0, v0);
                for i in 0..n {
                    q[i] += s * dq[i];
                    v[i] += s * dv[i];
                }
                (q, v)
            };
            let (q2, v2) = mid(0.5 * h, &v0, &a1);
            let a2 = f(&q2, &v2);
            let (q3, v3) = mid(0.5 * h, &v2, &a2);
            let a3 = f(&q3, &v3);
            let (q4, v4) = mid(h, &v3, &a3);
            let a4 = f(&q4, &v4);
            for i in 0..n {
                self.q[i] += h / 6.0 * (v0[i] + 2.0 * v2[i] + 2.0 * v3[i] + v4[i]);
                self.qd[i] += h / 6.0 * (a1[i] + 2.0 * a2[i] + 2.0 * a3[i] + a4[i]);
            }
        }
    }
}

impl Driver for SimArm {
    fn dof(&self) -> usize {
        self.model.dof()
    }

    fn read(&mut self, out: &mut JointState) -> Result<()> {
        if self.faults.latency_probability > 0.0 && self.rng.random::<f64>() < self.faults.latency_probability {
            self.stalled_reads += 1;
            std::thread::sleep(self.faults.latency_spike);
        }
        *out = self.true_state();
        for i in 0..self.model.dof() {
            if self.faults.angle_noise > 0.0 {
                let z: f64 = StandardNormal.sample(&mut self.rng);
                out.q[i] += self.faults.angle_noise * z;
            }
            if self.faults.velocity_noise > 0.0 {
                let z: f64 = StandardNormal.sample(&mut self.rng);
                out.qd[i] += self.faults.velocity_noise * z;
            }
        }
        Ok(())
    }

    fn write(&mut self, torques: &[f64]) -> Result<()> {
        let n = self.model.dof();
        if torques.len() != n {
            return Err(Error::Driver(format!("{} torques for {n} joints", torques.len())));
        }
        if self.faults.drop_probability > 0.0 && self.rng.random::<f64>() < self.faults.drop_probability {
            self.dropped_writes += 1;
            return Ok(());
        }
        self.torque[..n].copy_from_slice(torques);
        Ok(())
    }

    fn gravity(&self, q: &[f64], out: &mut [f64]) {
        self.model.inverse_dynamics(q, &[0.0; MAX_DOF], &[0.0; MAX_DOF], true, out);
    }

    fn ee_dim(&self) -> usize {
        2
    }

    fn end_effector(&self, q: &[f64], qd: &[f64], pos: &mut [f64], vel: &mut [f64]) {
        pos[..2].copy_from_slice(&self.model.end_effector(q));
        vel[..2].copy_from_slice(&self.model.end_effector_velocity(q, qd));
    }

    fn estop_pressed(&self) -> bool {
        self.estop_input
    }

    fn tick(&mut self, dt: f64) {
        self.advance(dt);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn end_effector_velocity_is_the_derivative_of_its_position() {
        let m = ArmModel::default();
        let (q, qd) = ([0.3, -0.7, 1.1], [0.5, -1.2, 2.0]);
        let h = 1e-6;
        let ahead: Vec<f64> = q.iter().zip(&qd).map(|(a, b)| a + h * b).collect();
        let behind: Vec<f64> = q.iter().zip(&qd).map(|(a, b)| a - h * b).collect();
        let (p1, p0) = (m.end_effector(&ahead), m.end_effector(&behind));
        let v = m.end_effector_velocity(&q, &qd);
        for k in 0..2 {
            let fd = (p1[k] - p0[k]) / (2.0 * h);
            assert!((fd - v[k]).abs() < 1e-7, "axis {k}: {fd} vs {}", v[k]);
        }
    }

    #[test]
    fn a_single_rod_matches_the_pendulum_formulas() {
        // One uniform rod of mass m, length l about its end: I = m l²/3, gravity torque
        // m g (l/2) cos θ.
        let model = ArmModel { lengths: vec![0.6], masses: vec![2.0], damping: vec![0.0], ..ArmModel::default() };
        let mut m = [[0.0; MAX_DOF]; MAX_DOF];
        model.mass_matrix(&[0.3], &mut m);
        assert!((m[0][0] - 2.0 * 0.36 / 3.0).abs() < 1e-12, "{}", m[0][0]);
        let mut tau = [0.0; MAX_DOF];
        model.inverse_dynamics(&[0.3], &[0.0], &[0.0], true, &mut tau);
        assert!((tau[0] - 2.0 * 9.81 * 0.3 * 0.3f64.cos()).abs() < 1e-12, "{}", tau[0]);
    }

    #[test]
    fn the_two_link_mass_matrix_matches_the_textbook() {
        // Spong's two-link arm with uniform rods: m11 = m1 lc1² + m2 (l1² + lc2² + 2 l1 lc2 c2)
        // + I1 + I2, m12 = m2 (lc2² + l1 lc2 c2) + I2, m22 = m2 lc2² + I2.
        let (l1, l2, m1, m2) = (0.5, 0.4, 1.2, 0.7);
        let model =
            ArmModel { lengths: vec![l1, l2], masses: vec![m1, m2], damping: vec![0.0; 2], ..ArmModel::default() };
        let q = [0.4, -1.1];
        let mut m = [[0.0; MAX_DOF]; MAX_DOF];
        model.mass_matrix(&q, &mut m);
        let (lc1, lc2, i1, i2) = (l1 / 2.0, l2 / 2.0, m1 * l1 * l1 / 12.0, m2 * l2 * l2 / 12.0);
        let c2 = q[1].cos();
        let m11 = m1 * lc1 * lc1 + m2 * (l1 * l1 + lc2 * lc2 + 2.0 * l1 * lc2 * c2) + i1 + i2;
        let m12 = m2 * (lc2 * lc2 + l1 * lc2 * c2) + i2;
        let m22 = m2 * lc2 * lc2 + i2;
        for (got, want) in [(m[0][0], m11), (m[0][1], m12), (m[1][0], m12), (m[1][1], m22)] {
            assert!((got - want).abs() < 1e-12, "{got} vs {want}");
        }
    }

    #[test]
    fn an_undamped_unforced_arm_conserves_energy() {
        let model = ArmModel { damping: vec![0.0; 3], substeps: 4, ..ArmModel::default() };
        let mut arm = SimArm::new(model, Faults::default(), &[0.3, 1.0, -0.7]).unwrap();
        let e0 = arm.model().energy(&arm.q, &arm.qd);
        for _ in 0..2000 {
            arm.advance(0.002);
        }
        let e1 = arm.model().energy(&arm.q, &arm.qd);
        assert!(arm.qd[..3].iter().any(|v| v.abs() > 0.5), "the arm fell and swings");
        assert!((e1 - e0).abs() < 1e-4 * e0.abs().max(1.0), "energy {e0} → {e1}");
    }

    #[test]
    fn damping_dissipates_and_the_arm_comes_to_rest_hanging_down() {
        let mut arm = SimArm::new(ArmModel::default(), Faults::default(), &[0.0, 0.0, 0.0]).unwrap();
        for _ in 0..40_000 {
            arm.advance(0.002);
        }
        let s = arm.true_state();
        assert!((s.q[0] + std::f64::consts::FRAC_PI_2).abs() < 1e-3, "{:?}", s.q);
        assert!(s.q[1].abs() < 1e-3 && s.q[2].abs() < 1e-3 && s.qd[..3].iter().all(|v| v.abs() < 1e-3), "{s:?}");
    }

    #[test]
    fn faults_are_injected_and_counted() {
        let faults = Faults {
            angle_noise: 0.01,
            drop_probability: 0.5,
            latency_probability: 0.2,
            latency_spike: Duration::from_micros(50),
            seed: 3,
            ..Faults::default()
        };
        let mut arm = SimArm::new(ArmModel::default(), faults, &[0.0; 3]).unwrap();
        let mut s = JointState::default();
        for _ in 0..200 {
            arm.read(&mut s).unwrap();
            arm.write(&[0.1, 0.1, 0.1]).unwrap();
        }
        assert!(arm.dropped_writes > 50 && arm.dropped_writes < 150, "{}", arm.dropped_writes);
        assert!(arm.stalled_reads > 10 && arm.stalled_reads < 80, "{}", arm.stalled_reads);
        assert!(s.q[0] != 0.0, "noisy angles");
        assert!(arm.write(&[0.0; 2]).is_err(), "wrong size");
    }

    #[test]
    fn bad_models_are_refused() {
        let m = ArmModel { masses: vec![1.0], ..ArmModel::default() };
        assert!(SimArm::new(m, Faults::default(), &[0.0; 3]).unwrap_err().to_string().contains("one entry per link"));
        assert!(SimArm::new(ArmModel::default(), Faults::default(), &[0.0; 2]).is_err());
        let m = ArmModel { lengths: vec![0.0; 3], ..ArmModel::default() };
        assert!(SimArm::new(m, Faults::default(), &[0.0; 3]).is_err());
    }
}
