//! The antipodal grasp sampler (Eppner et al. 2019, as used for DefGraspNets).
//!
//! One round draws `max(1, count / rotations)` area-uniform surface points p1. For each, the grasp
//! axis a is the inward face normal (or a direction drawn uniformly within `friction_cone_deg` of
//! it); the opposite contact p2 is the last point where the ray p1 + t·a leaves the object. Pairs
//! with 0 < |p2 − p1| ≤ [`MAX_GRASP_WIDTH`] are kept and give `rotations` poses, turned about a by
//! the angles −π + 2πk/rotations ({−π, −π/2, 0, π/2} for 4):
//!
//! R = R_align(ŷ → a) · R_y(angle), t = (p1 + p2)/2 − R·(0, 0, depth),
//!
//! so the hand's closing axis +y runs from p1 to p2 (finger 0 on p2's side), the approach axis is
//! +z, and the grasp axis crosses both flat contact faces at hand height z = depth (by default
//! [`DEFAULT_GRASP_DEPTH`] = 0.1 m, the authors' sampler's value, 14.6 mm nearer the fingertips
//! than the faces' centre [`FACE_CENTER_Z`]; at the centre a 7.4 cm sphere finds no pose clear of
//! the palm). A pose is rejected, in this order, if the open gripper's pads or its palm
//! intersect the object, if the closing region ([`CLOSING_REGION_HALF`] at
//! [`CLOSING_REGION_CENTER`]) misses it, or if [`first_contact`] fails. Rounds repeat until
//! `count` grasps are found or `max_points` surface points have been drawn.
//!
//! Each accepted grasp's row: `finger_q` from [`first_contact`], `width` =
//! [`contact_width`] (the inner faces' separation when both just touch), `contacts` = (p1, p2).
//! An object with fewer than `count` grasps gets one extra row whose `status` says how many were
//! found and why the rest were rejected (its numeric columns are NaN). All randomness comes from
//! `rng::stream(seed, object_id)`, so results do not depend on the thread count.

use std::f64::consts::PI;

use defgrasp_core::rng::{self, RngExt, StreamRng};
use defgrasp_core::schema::grasps::GraspRow;
use defgrasp_core::schema::objects::ObjectRow;
use nalgebra::{Matrix3, Point3, Rotation3, Unit, Vector3};
use rayon::prelude::*;

use crate::contact::{ContactError, FACE_CENTER_Z, contact_width, first_contact};
use crate::gripper::{
    CLOSING_REGION_CENTER, CLOSING_REGION_HALF, DEFAULT_GRASP_DEPTH, MAX_GRASP_WIDTH, Pose,
    RoundedBox, pad_box, palm_box,
};
use crate::surface::ObjectSurface;

/// Sampler settings (the `antipodal` flags).
#[derive(Debug, Clone, PartialEq)]
pub struct SamplerConfig {
    /// Grasps wanted per object.
    pub count: usize,
    /// Poses per grasp axis, evenly spaced about it.
    pub rotations: usize,
    /// Half-angle of the cone about the inward normal the grasp axis is drawn from (degrees; 0 = the normal).
    pub friction_cone_deg: f64,
    /// Give up on an object after this many surface points.
    pub max_points: usize,
    /// Hand-frame height (m, along the approach axis) at which the grasp axis crosses the pads'
    /// flat contact faces; within [`crate::contact::FACE_Z`].
    pub grasp_depth: f64,
}

impl Default for SamplerConfig {
    fn default() -> Self {
        SamplerConfig {
            count: 100,
            rotations: 4,
            friction_cone_deg: 0.0,
            max_points: 5000,
            grasp_depth: DEFAULT_GRASP_DEPTH,
        }
    }
}

/// Why a candidate was rejected. The first two apply to a surface point (all its rotations),
/// the rest to one pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Rejection {
    /// The ray along the axis leaves the object where it entered (no opposite side).
    NoOppositeContact,
    /// The contacts are farther apart than the gripper opens.
    TooWide,
    /// An open finger pad intersects the object.
    FingerCollision,
    /// The palm intersects the object.
    PalmCollision,
    /// The closing region between the pads misses the object.
    ClosingRegionEmpty,
    /// No surface vertex lies under a pad's flat contact face.
    NothingUnderPad,
    /// A finger would travel more than 40 mm to touch.
    TravelExceeded,
    /// A vertex under a contact face is inside the open pad.
    OpenPadPenetrates,
}

impl Rejection {
    pub const ALL: [Rejection; 8] = [
        Rejection::NoOppositeContact,
        Rejection::TooWide,
        Rejection::FingerCollision,
        Rejection::PalmCollision,
        Rejection::ClosingRegionEmpty,
        Rejection::NothingUnderPad,
        Rejection::TravelExceeded,
        Rejection::OpenPadPenetrates,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Rejection::NoOppositeContact => "no_opposite_contact",
            Rejection::TooWide => "too_wide",
            Rejection::FingerCollision => "finger_collision",
            Rejection::PalmCollision => "palm_collision",
            Rejection::ClosingRegionEmpty => "closing_region_empty",
            Rejection::NothingUnderPad => "nothing_under_pad",
            Rejection::TravelExceeded => "travel_exceeded",
            Rejection::OpenPadPenetrates => "open_pad_penetrates",
        }
    }

    fn from_contact(e: ContactError) -> Self {
        match e {
            ContactError::NothingUnderPad { .. } => Rejection::NothingUnderPad,
            ContactError::TravelExceeded { .. } => Rejection::TravelExceeded,
            ContactError::OpenPadPenetrates { .. } => Rejection::OpenPadPenetrates,
        }
    }
}

/// Rejection counts by reason.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Rejections(pub [u64; 8]);

impl Rejections {
    pub fn add(&mut self, r: Rejection) {
        self.0[r as usize] += 1;
    }

    pub fn get(&self, r: Rejection) -> u64 {
        self.0[r as usize]
    }

    pub fn total(&self) -> u64 {
        self.0.iter().sum()
    }

    pub fn merge(&mut self, other: &Rejections) {
        for (a, b) in self.0.iter_mut().zip(other.0) {
            *a += b;
        }
    }

    /// The non-zero counts, largest first: `too_wide 120, finger_collision 8`.
    pub fn describe(&self) -> String {
        let mut v: Vec<(Rejection, u64)> = Rejection::ALL
            .iter()
            .map(|&r| (r, self.get(r)))
            .filter(|&(_, n)| n > 0)
            .collect();
        v.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        if v.is_empty() {
            return "none".into();
        }
        v.iter()
            .map(|(r, n)| format!("{} {n}", r.name()))
            .collect::<Vec<_>>()
            .join(", ")
    }
}

/// The sampler's result for one object.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleResult {
    /// `grasps` rows: the accepted grasps (status `ok`, grasp_id 0, 1, …), then, if fewer than
    /// `count` were found or the object is unusable, one row saying why.
    pub rows: Vec<GraspRow>,
    /// Accepted grasps.
    pub found: usize,
    pub rejections: Rejections,
    /// Surface points drawn.
    pub points: usize,
    /// Sampling rounds run.
    pub rounds: usize,
}

/// The rotation taking the hand's +y onto `axis` along the shortest arc (a half turn about x when
/// `axis` is −y).
pub fn align_closing_axis(axis: &Vector3<f64>) -> Matrix3<f64> {
    Rotation3::rotation_between(&Vector3::y(), axis)
        .unwrap_or_else(|| Rotation3::from_axis_angle(&Vector3::x_axis(), PI))
        .into_inner()
}

/// The hand pose for a grasp axis (unit, from contact 1 to contact 2), the contacts' midpoint and
/// a rotation `angle` (rad) about the axis: closing axis along `axis`, the contact faces' centres
/// on the axis and their midpoint at `centre`.
pub fn grasp_pose(axis: &Vector3<f64>, centre: &Point3<f64>, angle: f64) -> Pose {
    grasp_pose_at(axis, centre, angle, FACE_CENTER_Z)
}

/// [`grasp_pose`] with the hand point (0, 0, `depth`) at `centre` instead of the faces' centre.
pub fn grasp_pose_at(axis: &Vector3<f64>, centre: &Point3<f64>, angle: f64, depth: f64) -> Pose {
    let rotation = align_closing_axis(axis)
        * Rotation3::from_axis_angle(&Vector3::y_axis(), angle).into_inner();
    let translation = centre.coords - rotation * Vector3::new(0.0, 0.0, depth);
    Pose {
        rotation,
        translation,
    }
}

/// The rotation angles about the grasp axis: −π + 2πk/n, k = 0 … n−1.
pub fn rotation_angles(n: usize) -> Vec<f64> {
    (0..n)
        .map(|k| -PI + 2.0 * PI * k as f64 / n as f64)
        .collect()
}

/// A unit direction drawn uniformly from the spherical cap of half-angle `half_angle` (rad)
/// about unit `centre`.
fn sample_cone(centre: &Vector3<f64>, half_angle: f64, rng: &mut StreamRng) -> Vector3<f64> {
    if half_angle <= 0.0 {
        return *centre;
    }
    let cos_t = 1.0 - rng.random::<f64>() * (1.0 - half_angle.cos());
    let sin_t = (1.0 - cos_t * cos_t).max(0.0).sqrt();
    let phi = 2.0 * PI * rng.random::<f64>();
    let helper = if centre.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let u = Unit::new_normalize(centre.cross(&helper));
    let v = centre.cross(&u);
    (centre * cos_t + u.into_inner() * (sin_t * phi.cos()) + v * (sin_t * phi.sin())).normalize()
}

fn closing_region(pose: &Pose) -> RoundedBox {
    RoundedBox {
        center: pose.apply(&Point3::from(Vector3::from(CLOSING_REGION_CENTER))),
        axes: pose.rotation,
        half: Vector3::from(CLOSING_REGION_HALF),
        radius: 0.0,
    }
}

/// Why the open gripper at a pose cannot grasp the object.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Misfit {
    /// The open pad of this finger (0 or 1) intersects the object.
    Finger(usize),
    Palm,
    /// The closing region between the pads does not touch the object.
    ClosingRegionEmpty,
}

/// The open-gripper part of a valid grasp, the sampler's and the planner's: neither open pad
/// nor the palm intersects the object, and the closing region between the pads touches it.
pub fn check_open_gripper(surface: &ObjectSurface, pose: &Pose) -> Result<(), Misfit> {
    if let Some(f) = (0..2).find(|&f| surface.intersects(&pad_box(pose, f, 0.0))) {
        return Err(Misfit::Finger(f));
    }
    if surface.intersects(&palm_box(pose)) {
        return Err(Misfit::Palm);
    }
    if !surface.intersects(&closing_region(pose)) {
        return Err(Misfit::ClosingRegionEmpty);
    }
    Ok(())
}

/// Checks one pose against the object; on success its first-contact finger positions.
pub fn check_pose(surface: &ObjectSurface, pose: &Pose) -> Result<[f64; 2], Rejection> {
    check_open_gripper(surface, pose).map_err(|m| match m {
        Misfit::Finger(_) => Rejection::FingerCollision,
        Misfit::Palm => Rejection::PalmCollision,
        Misfit::ClosingRegionEmpty => Rejection::ClosingRegionEmpty,
    })?;
    first_contact(&surface.vertices, pose).map_err(Rejection::from_contact)
}

fn unusable(object_id: &str, status: String) -> GraspRow {
    GraspRow {
        object_id: object_id.to_string(),
        grasp_id: 0,
        pose: [f64::NAN; 16],
        width: f64::NAN,
        finger_q: [f64::NAN; 2],
        contacts: [f64::NAN; 6],
        status,
    }
}

/// Samples up to `cfg.count` antipodal grasps of one object (see the module docs).
pub fn sample_grasps(object: &ObjectRow, cfg: &SamplerConfig, seed: u64) -> SampleResult {
    match ObjectSurface::from_object(object) {
        Ok(surface) => sample_surface(&surface, &object.object_id, cfg, seed),
        Err(e) => SampleResult {
            rows: vec![unusable(&object.object_id, format!("bad_mesh: {e}"))],
            found: 0,
            rejections: Rejections::default(),
            points: 0,
            rounds: 0,
        },
    }
}

/// [`sample_grasps`] on an already built surface.
pub fn sample_surface(
    surface: &ObjectSurface,
    object_id: &str,
    cfg: &SamplerConfig,
    seed: u64,
) -> SampleResult {
    let mut result = SampleResult {
        rows: Vec::new(),
        found: 0,
        rejections: Rejections::default(),
        points: 0,
        rounds: 0,
    };
    let rotations = cfg.rotations.max(1);
    let angles = rotation_angles(rotations);
    let per_round = (cfg.count / rotations).max(1);
    let cone = cfg.friction_cone_deg.to_radians();
    let mut rng = rng::stream(seed, object_id);
    let rows = &mut result.rows;
    'rounds: while result.found < cfg.count && result.points < cfg.max_points {
        result.rounds += 1;
        for _ in 0..per_round {
            if result.points >= cfg.max_points {
                break;
            }
            result.points += 1;
            let (p1, normal) = surface.sample_point(&mut rng);
            let axis = sample_cone(&-normal, cone, &mut rng);
            let Some(p2) = surface.last_hit(&p1, &axis) else {
                result.rejections.add(Rejection::NoOppositeContact);
                continue;
            };
            let span = (p2 - p1).dot(&axis);
            if span <= 1e-9 * surface.diameter.max(1e-3) {
                result.rejections.add(Rejection::NoOppositeContact);
                continue;
            }
            if span > MAX_GRASP_WIDTH {
                result.rejections.add(Rejection::TooWide);
                continue;
            }
            let centre = Point3::from((p1.coords + p2.coords) / 2.0);
            for &angle in &angles {
                let pose = grasp_pose_at(&axis, &centre, angle, cfg.grasp_depth);
                match check_pose(surface, &pose) {
                    Ok(q) => {
                        rows.push(GraspRow {
                            object_id: object_id.to_string(),
                            grasp_id: result.found as u32,
                            pose: pose.to_row_major(),
                            width: contact_width(&q),
                            finger_q: q,
                            contacts: [p1.x, p1.y, p1.z, p2.x, p2.y, p2.z],
                            status: defgrasp_core::schema::STATUS_OK.into(),
                        });
                        result.found += 1;
                        if result.found == cfg.count {
                            break 'rounds;
                        }
                    }
                    Err(r) => result.rejections.add(r),
                }
            }
        }
    }
    if result.found < cfg.count {
        let mut row = unusable(
            object_id,
            format!(
                "too_few: {} of {} grasps after {} surface points; rejected: {}",
                result.found,
                cfg.count,
                result.points,
                result.rejections.describe()
            ),
        );
        row.grasp_id = result.found as u32;
        rows.push(row);
    }
    result
}

/// [`sample_grasps`] for every object, in parallel; the results are in input order and do not
/// depend on the thread count.
pub fn sample_objects(objects: &[ObjectRow], cfg: &SamplerConfig, seed: u64) -> Vec<SampleResult> {
    objects
        .par_iter()
        .map(|o| sample_grasps(o, cfg, seed))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_put_the_closing_axis_on_the_grasp_axis() {
        assert_eq!(rotation_angles(4), vec![-PI, -PI / 2.0, 0.0, PI / 2.0]);
        let mut rng = rng::stream(3, "axes");
        let centre = Point3::new(0.01, -0.02, 0.03);
        let mut axes: Vec<Vector3<f64>> = (0..50)
            .map(|_| {
                Vector3::new(
                    rng.random::<f64>() - 0.5,
                    rng.random::<f64>() - 0.5,
                    rng.random::<f64>() - 0.5,
                )
                .normalize()
            })
            .collect();
        axes.extend([Vector3::y(), -Vector3::y(), Vector3::x()]);
        for a in &axes {
            for angle in rotation_angles(4) {
                let p = grasp_pose(a, &centre, angle);
                let r = p.rotation;
                assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
                assert!((r.determinant() - 1.0).abs() < 1e-12);
                assert!((p.closing_axis() - a).norm() < 1e-12);
                assert!((p.apply(&Point3::new(0.0, 0.0, FACE_CENTER_Z)) - centre).norm() < 1e-12);
            }
        }
        // the four rotations give four different approach directions, a quarter turn apart
        let app: Vec<_> = rotation_angles(4)
            .iter()
            .map(|&t| grasp_pose(&axes[0], &centre, t).approach_axis())
            .collect();
        for k in 0..4 {
            assert!(app[k].dot(&app[(k + 1) % 4]).abs() < 1e-12);
        }
    }

    #[test]
    fn cone_samples_stay_in_the_cone() {
        let mut rng = rng::stream(0, "cone");
        let c = Vector3::new(0.3, -0.5, 0.8).normalize();
        let half = 20f64.to_radians();
        let mut widest: f64 = 0.0;
        for _ in 0..2000 {
            let d = sample_cone(&c, half, &mut rng);
            assert!((d.norm() - 1.0).abs() < 1e-12);
            let ang = d.dot(&c).clamp(-1.0, 1.0).acos();
            assert!(ang <= half + 1e-12);
            widest = widest.max(ang);
        }
        assert!(widest > 0.9 * half);
    }
}
