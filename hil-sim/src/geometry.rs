//! The plant's geometry on `nalgebra`: positions, velocities and offsets as [`Vec3`],
//! orientations as unit quaternions ([`Orientation`]), an effector's pose as an isometry,
//! and the action layout's 6D rotation dims to and from rotations.
//!
//! The layout's 6D representation is the first two columns of the rotation matrix relative
//! to home, minus the identity's columns, so all zeros is the home orientation
//! (`layout.rs`). Six numbers are not always a rotation: [`rotation_from_6d`]
//! orthonormalises them (Gram–Schmidt, the usual decoding of the 6D representation), and
//! takes the identity's axis where a column carries no direction, so any finite input
//! gives a proper rotation.

use nalgebra::{Matrix3, Rotation3, Unit, UnitQuaternion, Vector3};

/// A point, offset or velocity in metres (per second), world axes unless said otherwise.
pub type Vec3 = Vector3<f64>;

/// An orientation relative to home.
pub type Orientation = UnitQuaternion<f64>;

/// Below this length a 6D column carries no direction.
const DEGENERATE: f64 = 1e-9;

/// `[x, y, z]`.
pub const fn vec3(x: f64, y: f64, z: f64) -> Vec3 {
    Vec3::new(x, y, z)
}

/// The rotation whose first two columns are `six[0..3]` and `six[3..6]` plus the
/// identity's, orthonormalised.
pub fn rotation_from_6d(six: &[f64; 6]) -> Orientation {
    let a = vec3(1.0 + six[0], six[1], six[2]);
    let b = vec3(six[3], 1.0 + six[4], six[5]);
    let x = a.try_normalize(DEGENERATE).unwrap_or_else(Vec3::x);
    let y = (b - x * x.dot(&b))
        .try_normalize(DEGENERATE)
        .unwrap_or_else(|| perpendicular(&x));
    let z = x.cross(&y);
    let basis = Matrix3::from_columns(&[x, y, z]);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(basis))
}

/// A unit vector perpendicular to the unit vector `x`.
fn perpendicular(x: &Vec3) -> Vec3 {
    let helper = if x.x.abs() < 0.9 {
        Vec3::x()
    } else {
        Vec3::y()
    };
    (helper - x * x.dot(&helper)).normalize()
}

/// The layout's six numbers of `rotation`: its first two columns minus the identity's.
pub fn six_d(rotation: &Orientation) -> [f64; 6] {
    let m = rotation.to_rotation_matrix();
    let (c0, c1) = (m.matrix().column(0), m.matrix().column(1));
    [c0[0] - 1.0, c0[1], c0[2], c1[0], c1[1] - 1.0, c1[2]]
}

/// The orientation a fraction `t` of the way from `from` to `to` along the shorter arc
/// (spherical interpolation; equal ends give `from` exactly).
///
/// The relative rotation's angle comes from `atan2`, which stays exact for the tiny steps
/// of a lag where `acos` (and so a plain slerp) loses half the digits, and the result is
/// renormalised: a lag applied thousands of times per episode keeps a unit quaternion.
pub fn toward(from: &Orientation, to: &Orientation, t: f64) -> Orientation {
    // The common case (a target reached, or never commanded) costs one comparison.
    if from == to {
        return *from;
    }
    let delta = from.inverse() * to;
    // q and −q are the same rotation: take the one on the near side (w ≥ 0).
    let (w, v) = (delta.scalar(), delta.vector().into_owned());
    let (w, v) = if w < 0.0 { (-w, -v) } else { (w, v) };
    let sine = v.norm();
    if sine == 0.0 {
        return *from;
    }
    let angle = 2.0 * sine.atan2(w);
    let step = UnitQuaternion::from_axis_angle(&Unit::new_unchecked(v / sine), angle * t);
    UnitQuaternion::new_normalize((from * step).into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn orthonormal(q: &Orientation) -> bool {
        let m = q.to_rotation_matrix();
        let m = m.matrix();
        (m.transpose() * m - Matrix3::identity()).abs().max() < 1e-12
            && (m.determinant() - 1.0).abs() < 1e-12
    }

    #[test]
    fn zeros_are_the_identity_exactly_and_back() {
        let q = rotation_from_6d(&[0.0; 6]);
        assert_eq!(q, Orientation::identity());
        assert_eq!(six_d(&q), [0.0; 6]);
        // Interpolating between identities stays the identity, bit for bit: a plant whose
        // rotations are never commanded measures exact zeros.
        let id = Orientation::identity();
        assert_eq!(toward(&id, &id, 0.3), id);
    }

    #[test]
    fn a_rotation_round_trips_through_its_six_numbers() {
        let q = Orientation::from_euler_angles(0.3, -0.5, 1.1);
        let back = rotation_from_6d(&six_d(&q));
        assert!(back.angle_to(&q) < 1e-12);
    }

    #[test]
    fn any_six_numbers_give_a_proper_rotation() {
        for six in [
            [0.2, -0.1, 0.3, 0.05, 0.4, -0.2], // skewed, unnormalised columns
            [-1.0, 0.0, 0.0, 0.0, 0.0, 0.0],   // first column zero
            [0.0, 0.0, 0.0, 1.0, -1.0, 0.0],   // second column along the first
            [-1.0, 0.0, 0.0, 0.0, -1.0, 0.0],  // both zero
            [1e6, -3e5, 2e5, -1e6, 4e5, 7e5],  // huge
        ] {
            let q = rotation_from_6d(&six);
            assert!(orthonormal(&q), "{six:?}");
            // The first column keeps the first 6D column's direction when it has one.
            let a = vec3(1.0 + six[0], six[1], six[2]);
            if a.norm() > 1e-6 {
                let x = q.to_rotation_matrix().matrix().column(0).into_owned();
                assert!((x - a.normalize()).norm() < 1e-9, "{six:?}");
            }
        }
    }

    #[test]
    fn toward_moves_along_the_shorter_arc() {
        let from = Orientation::identity();
        let to = Orientation::from_axis_angle(&Vec3::z_axis(), 1.0);
        let half = toward(&from, &to, 0.5);
        assert!((half.angle() - 0.5).abs() < 1e-12);
        // The same target written with the other sign: the same path.
        let flipped = UnitQuaternion::new_unchecked(-to.into_inner());
        assert!(toward(&from, &flipped, 0.5).angle_to(&half) < 1e-12);
        // A half turn is still interpolated, never a jump or a NaN.
        let turn = Orientation::from_axis_angle(&Vec3::x_axis(), core::f64::consts::PI);
        let mid = toward(&from, &turn, 0.5);
        assert!((mid.angle() - core::f64::consts::FRAC_PI_2).abs() < 1e-9);
        // Ten thousand tiny lag steps stay on the unit sphere and converge.
        let mut q = from;
        for _ in 0..10_000 {
            q = toward(&q, &to, 0.01);
        }
        assert!((q.coords.norm() - 1.0).abs() < 1e-14);
        assert!(q.angle_to(&to) < 1e-12);
    }
}
