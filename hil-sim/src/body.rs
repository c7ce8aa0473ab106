//! The robot's body: how the end effectors, grippers and head follow issued action frames.
//!
//! Each Cartesian end effector is a critically damped servo on its position with velocity
//! feed-forward from the setpoint stream and an acceleration limit (the motors' torque). The
//! servo runs [`SUBSTEPS`] times per control frame and interpolates linearly between
//! consecutive frames, as a servo-rate interpolator would. This is what gives the toss its
//! difficulty: a smooth swing is tracked closely, but a pause at a chunk boundary brings the
//! arm to rest, and the acceleration limit leaves too little time to rebuild the release
//! velocity before the release frame. Each effector's orientation is a rotation (its 6D
//! dims decoded and orthonormalised, `geometry`) that follows the interpolated target along
//! the sphere of rotations with a first-order lag. The tasks are position tasks
//! (`layout.rs`): what a hand holds keeps its offset in world axes, so orientations do not
//! enter success. Grippers and head joints follow first-order lags (they do not enter
//! success except the grippers' open/close timing).

use crate::geometry::{Orientation, Vec3, rotation_from_6d, six_d, toward, vec3};
use crate::layout::{ACTION_DIMS, Action, EFFECTORS, Effector, HEAD_PAN, LEFT_GRIPPER};

/// Servo sub-steps per control frame (120 Hz at 30 Hz frames).
pub const SUBSTEPS: usize = 4;

/// Dynamics of the simulated body.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyParams {
    /// Control rate, Hz.
    pub rate_hz: f64,
    /// Servo natural frequency, rad/s (critically damped).
    pub omega: f64,
    /// Largest end-effector linear acceleration, m/s².
    pub accel_max: f64,
    /// Gripper time constant, s.
    pub gripper_tau: f64,
    /// Rotation and head time constant, s.
    pub joint_tau: f64,
}

impl BodyParams {
    /// The S1-like defaults the tasks are calibrated with.
    pub const S1: Self = Self {
        rate_hz: 30.0,
        omega: 40.0,
        accel_max: 14.0,
        gripper_tau: 0.025,
        joint_tau: 0.05,
    };

    /// Sub-step length, s.
    pub fn dt(&self) -> f64 {
        1.0 / (self.rate_hz * SUBSTEPS as f64)
    }
}

/// One first-order lag step of `x` toward `target` over `dt` with time constant `tau`.
pub fn lag(x: f64, target: f64, dt: f64, tau: f64) -> f64 {
    x + (target - x) * (1.0 - (-dt / tau).exp())
}

/// The simulated body: positions are offsets from each effector's home, like the action.
#[derive(Debug, Clone, PartialEq)]
pub struct Body {
    params: BodyParams,
    home: [Vec3; EFFECTORS],
    /// Measured value of every action dim (positions for the Cartesian dims, the
    /// orientation's six numbers for the rotation dims).
    q: [f64; ACTION_DIMS],
    /// Linear velocity of each effector.
    v: [Vec3; EFFECTORS],
    /// Measured orientation of each effector.
    rotation: [Orientation; EFFECTORS],
    prev_target: [f64; ACTION_DIMS],
    target: [f64; ACTION_DIMS],
    prev_rotation_target: [Orientation; EFFECTORS],
    rotation_target: [Orientation; EFFECTORS],
    issued: Action,
}

/// The orientation `action`-like values `q` command for `e`.
fn commanded_rotation(q: &[f64; ACTION_DIMS], e: Effector) -> Orientation {
    let b = e.base() + 3;
    rotation_from_6d(&[q[b], q[b + 1], q[b + 2], q[b + 3], q[b + 4], q[b + 5]])
}

impl Body {
    /// A body at rest at `initial` (its hold action), with effector homes `home` (world).
    pub fn new(params: BodyParams, home: [Vec3; EFFECTORS], initial: &Action) -> Self {
        let mut q = [0.0; ACTION_DIMS];
        for (x, a) in q.iter_mut().zip(initial.0.iter()) {
            *x = f64::from(*a);
        }
        let rotation = Effector::ALL.map(|e| commanded_rotation(&q, e));
        for e in Effector::ALL {
            let b = e.base() + 3;
            q[b..b + 6].copy_from_slice(&six_d(&rotation[e as usize]));
        }
        Self {
            params,
            home,
            q,
            v: [Vec3::zeros(); EFFECTORS],
            rotation,
            prev_target: q,
            target: q,
            prev_rotation_target: rotation,
            rotation_target: rotation,
            issued: *initial,
        }
    }

    /// The dynamics in use.
    pub fn params(&self) -> &BodyParams {
        &self.params
    }

    /// Starts a control frame that issues `issued`.
    pub fn begin_frame(&mut self, issued: &Action) {
        self.prev_target = self.target;
        for (t, a) in self.target.iter_mut().zip(issued.0.iter()) {
            *t = f64::from(*a);
        }
        self.prev_rotation_target = self.rotation_target;
        self.rotation_target = Effector::ALL.map(|e| commanded_rotation(&self.target, e));
        self.issued = *issued;
    }

    /// Advances sub-step `j` (1-based, `1..=SUBSTEPS`) of the current frame.
    pub fn substep(&mut self, j: usize) {
        let p = self.params;
        let dt = p.dt();
        let frac = j as f64 / SUBSTEPS as f64;
        // The servo acts on the state at the start of the sub-step, so it compares it with
        // the reference at that instant (comparing with the end would make it lead by one
        // sub-step: 1.4 cm at toss speeds).
        let frac_start = (j - 1) as f64 / SUBSTEPS as f64;
        let kp = p.omega * p.omega;
        let kd = 2.0 * p.omega;
        let turn = 1.0 - (-dt / p.joint_tau).exp();
        for e in Effector::ALL {
            let (b, i) = (e.base(), e as usize);
            let mut acc = Vec3::zeros();
            for (k, a) in acc.iter_mut().enumerate() {
                let r0 = self.prev_target[b + k];
                let r1 = self.target[b + k];
                let reference = r0 + (r1 - r0) * frac_start;
                let v_ff = (r1 - r0) * p.rate_hz;
                *a = kp * (reference - self.q[b + k]) + kd * (v_ff - self.v[i][k]);
            }
            let norm = acc.norm();
            if norm > p.accel_max {
                acc *= p.accel_max / norm;
            }
            // Semi-implicit Euler: stable at omega·dt = 1/3.
            self.v[i] += acc * dt;
            for k in 0..3 {
                self.q[b + k] += self.v[i][k] * dt;
            }
            // The orientation lags behind the target interpolated along the sphere.
            let reference = toward(
                &self.prev_rotation_target[i],
                &self.rotation_target[i],
                frac,
            );
            let turned = toward(&self.rotation[i], &reference, turn);
            // The six measured numbers change only when the orientation does.
            if turned != self.rotation[i] {
                self.rotation[i] = turned;
                self.q[b + 3..b + 9].copy_from_slice(&six_d(&turned));
            }
        }
        for d in LEFT_GRIPPER..HEAD_PAN {
            let reference = self.interp(d, frac);
            self.q[d] = lag(self.q[d], reference, dt, p.gripper_tau);
        }
        for d in HEAD_PAN..ACTION_DIMS {
            let reference = self.interp(d, frac);
            self.q[d] = lag(self.q[d], reference, dt, p.joint_tau);
        }
    }

    fn interp(&self, d: usize, frac: f64) -> f64 {
        self.prev_target[d] + (self.target[d] - self.prev_target[d]) * frac
    }

    /// Measured value of action dim `d`.
    pub fn measured(&self, d: usize) -> f64 {
        self.q[d]
    }

    /// Measured world position of `e`.
    pub fn world(&self, e: Effector) -> Vec3 {
        let b = e.base();
        self.home[e as usize] + vec3(self.q[b], self.q[b + 1], self.q[b + 2])
    }

    /// Measured orientation of `e` (relative to home, whose axes are the world's).
    pub fn rotation(&self, e: Effector) -> Orientation {
        self.rotation[e as usize]
    }

    /// Where something `e` holds at `offset` (world axes) from it is: a pen tip, a blade,
    /// a grasped object.
    pub fn holding(&self, e: Effector, offset: &Vec3) -> Vec3 {
        self.world(e) + offset
    }

    /// Home (world) of `e`: the world position of action offset zero.
    pub fn home(&self, e: Effector) -> Vec3 {
        self.home[e as usize]
    }

    /// Linear velocity of `e`, m/s.
    pub fn velocity(&self, e: Effector) -> Vec3 {
        self.v[e as usize]
    }

    /// The last issued action (the one that holds the current target).
    pub fn issued(&self) -> &Action {
        &self.issued
    }

    /// Writes the body part of a state (dims `0..40`).
    pub fn write_state(&self, s: &mut [f32]) {
        for (d, q) in self.q.iter().enumerate() {
            s[d] = *q as f32;
        }
        for e in Effector::ALL {
            for k in 0..3 {
                s[e.velocity_base() + k] = self.v[e as usize][k] as f32;
            }
        }
    }
}

/// When a closed gripper opens through one half under the command sequence `targets`:
/// `targets[0]` is the command of the frame before (the gripper is at rest there) and
/// `targets[1..]` the following frames. Returns seconds from the start of the frame of
/// `targets[1]`. Plans use it to time a release with the same model [`Body`] integrates.
pub fn gripper_open_delay(params: &BodyParams, targets: &[f64]) -> f64 {
    let dt = params.dt();
    let mut x = targets.first().copied().unwrap_or(1.0);
    let mut t = 0.0;
    for w in targets.windows(2) {
        let (prev, target) = (w[0], w[1]);
        for j in 1..=SUBSTEPS {
            let reference = prev + (target - prev) * j as f64 / SUBSTEPS as f64;
            let before = x;
            x = lag(x, reference, dt, params.gripper_tau);
            t += dt;
            if before >= 0.5 && x < 0.5 {
                // The plant notices the crossing at the end of the sub-step, so does this.
                return t;
            }
        }
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    fn home() -> [Vec3; 3] {
        [
            vec3(0.3, 0.25, 1.0),
            vec3(0.3, -0.25, 1.0),
            vec3(0.0, 0.0, 1.2),
        ]
    }

    #[test]
    fn holds_still_at_rest() {
        let mut body = Body::new(BodyParams::S1, home(), &Action::ZERO);
        for _ in 0..30 {
            body.begin_frame(&Action::ZERO);
            for j in 1..=SUBSTEPS {
                body.substep(j);
            }
        }
        assert_eq!(body.world(Effector::Left), vec3(0.3, 0.25, 1.0));
        // Never commanded, the orientation stays the identity exactly.
        assert!((3..9).all(|d| body.measured(d) == 0.0));
    }

    #[test]
    fn the_orientation_follows_a_commanded_rotation_as_a_rotation() {
        use crate::geometry::six_d;
        let mut body = Body::new(BodyParams::S1, home(), &Action::ZERO);
        // A quarter turn about z for the right hand, written as its six numbers.
        let target = Orientation::from_axis_angle(&Vec3::z_axis(), core::f64::consts::FRAC_PI_2);
        let mut a = Action::ZERO;
        for (d, x) in six_d(&target).iter().enumerate() {
            a.0[12 + d] = *x as f32;
        }
        let mut angles = Vec::new();
        for _ in 0..30 {
            body.begin_frame(&a);
            for j in 1..=SUBSTEPS {
                body.substep(j);
            }
            angles.push(body.rotation(Effector::Right).angle_to(&target));
        }
        // It closes in monotonically with the joint lag, and arrives within a second.
        assert!(angles.windows(2).all(|w| w[1] <= w[0]), "{angles:?}");
        assert!(angles[29] < 1e-3, "{angles:?}");
        // The measured six numbers are those of a proper rotation, and the left hand did
        // not turn.
        let six: Vec<f64> = (12..18).map(|d| body.measured(d)).collect();
        let back = rotation_from_6d(&six.clone().try_into().expect("six"));
        assert!(
            back.angle_to(&body.rotation(Effector::Right)) < 1e-9,
            "{six:?}"
        );
        assert_eq!(body.rotation(Effector::Left), Orientation::identity());
        // Commanded six numbers that are no rotation (columns neither unit nor
        // orthogonal) are measured as the nearest proper one.
        let mut skewed = Action::ZERO;
        for (d, x) in [0.3f32, 0.2, 0.0, 0.4, 0.1, 0.0].iter().enumerate() {
            skewed.0[3 + d] = *x;
        }
        for _ in 0..60 {
            body.begin_frame(&skewed);
            for j in 1..=SUBSTEPS {
                body.substep(j);
            }
        }
        let left: [f64; 6] = core::array::from_fn(|d| body.measured(3 + d));
        let (c0, c1) = (
            vec3(1.0 + left[0], left[1], left[2]),
            vec3(left[3], 1.0 + left[4], left[5]),
        );
        assert!((c0.norm() - 1.0).abs() < 1e-9 && (c1.norm() - 1.0).abs() < 1e-9);
        assert!(c0.dot(&c1).abs() < 1e-9, "{left:?}");
    }

    #[test]
    fn tracks_a_constant_velocity_ramp() {
        let mut body = Body::new(BodyParams::S1, home(), &Action::ZERO);
        let mut a = Action::ZERO;
        for f in 1..=60 {
            a.0[9] = 0.01 * f as f32; // 0.3 m/s along x
            body.begin_frame(&a);
            for j in 1..=SUBSTEPS {
                body.substep(j);
            }
        }
        assert!((body.measured(9) - 0.6).abs() < 1e-3);
        assert!((body.velocity(Effector::Right)[0] - 0.3).abs() < 1e-3);
    }

    #[test]
    fn gripper_delay_is_a_few_tens_of_ms() {
        let d = gripper_open_delay(&BodyParams::S1, &[1.0, 0.5, 0.0, 0.0, 0.0, 0.0]);
        assert!(d > 0.01 && d < 0.08, "{d}");
    }
}
