//! An [`EpisodeRecording`] as a Rerun `.rrd` file (cargo feature `rerun`): the entities
//! of the module's table, on the timeline `frame`.

use super::{ARMS, EpisodeRecording, RecordError, intervention_level};
use rerun::{LineStrips3D, Points3D, RecordingStream, Scalars, SeriesLines, TextLog};
use std::path::Path;

/// The timeline every entity is logged on: the episode frame (30 per second).
pub const TIMELINE: &str = "frame";

/// Writes `recording` to `path` (created or replaced), and waits until it is on disk.
pub fn write_rrd(recording: &EpisodeRecording, path: &Path) -> Result<(), RecordError> {
    let fail = |why: String| RecordError::Write {
        path: path.display().to_string(),
        why,
    };
    let rec = rerun::RecordingStreamBuilder::new("smoothrl")
        .recording_name(recording.title.clone())
        // Whatever `RERUN` says in the environment: the user asked for a file.
        .enabled(true)
        .save(path)
        .map_err(|e| fail(e.to_string()))?;
    log_all(&rec, recording).map_err(|e| fail(e.to_string()))?;
    rec.flush_blocking().map_err(|e| fail(e.to_string()))?;
    Ok(())
}

fn log_all(rec: &RecordingStream, r: &EpisodeRecording) -> rerun::RecordingStreamResult<()> {
    for arm in ARMS {
        let a = arm.name();
        for what in ["reference", "issued"] {
            rec.log_static(
                format!("action/{a}/{what}"),
                &SeriesLines::new().with_names(["x", "y", "z", "gripper"]),
            )?;
        }
    }
    rec.log_static(
        "limiter/clamps",
        &SeriesLines::new().with_names(["position", "velocity", "acceleration", "jerk"]),
    )?;
    for (i, arm) in ARMS.iter().enumerate() {
        let path: Vec<[f32; 3]> = r.frames.iter().map(|f| f.issued[i]).collect();
        rec.log_static(
            format!("world/{}/path", arm.name()),
            &LineStrips3D::new([path]).with_radii([0.002]),
        )?;
    }
    for f in &r.frames {
        rec.set_time_sequence(TIMELINE, i64::from(f.frame));
        for (i, arm) in ARMS.iter().enumerate() {
            let a = arm.name();
            rec.log(
                format!("world/{a}/issued"),
                &Points3D::new([f.issued[i]]).with_radii([0.01]),
            )?;
            let [x, y, z] = f.reference[i];
            rec.log(
                format!("action/{a}/reference"),
                &Scalars::new([x, y, z, f.reference_gripper[i]].map(f64::from)),
            )?;
            let [x, y, z] = f.issued[i];
            rec.log(
                format!("action/{a}/issued"),
                &Scalars::new([x, y, z, f.issued_gripper[i]].map(f64::from)),
            )?;
        }
        rec.log(
            "operator/intervention",
            &Scalars::new([intervention_level(f.intervention)]),
        )?;
    }
    for c in &r.chunks {
        rec.set_time_sequence(TIMELINE, i64::from(c.frame));
        for (i, arm) in ARMS.iter().enumerate() {
            let a = arm.name();
            rec.log(
                format!("world/{a}/measured"),
                &Points3D::new([c.measured[i]]).with_radii([0.012]),
            )?;
            for (region, points, colour) in [
                ("committed", &c.committed[i], [150, 150, 150]),
                ("execution", &c.execution[i], [40, 180, 60]),
                ("discarded", &c.discarded[i], [220, 70, 50]),
            ] {
                rec.log(
                    format!("world/{a}/chunk/{region}"),
                    &LineStrips3D::new([points.clone()])
                        .with_radii([0.004])
                        .with_colors([rerun::Color::from_rgb(colour[0], colour[1], colour[2])]),
                )?;
            }
        }
    }
    for v in &r.values {
        rec.set_time_sequence(TIMELINE, i64::from(v.frame));
        rec.log("critic/q", &Scalars::new([v.q]))?;
        rec.log("critic/q_spread", &Scalars::new([v.spread]))?;
    }
    for w in &r.clamps {
        rec.set_time_sequence(TIMELINE, i64::from(w.frame));
        let c = w.clamps;
        rec.log(
            "limiter/clamps",
            &Scalars::new([c.position, c.velocity, c.acceleration, c.jerk].map(f64::from)),
        )?;
    }
    rec.set_time_sequence(TIMELINE, i64::from(r.end_frame));
    rec.log(
        "episode/outcome",
        &TextLog::new(format!("{}: {:?}", r.title, r.outcome)),
    )?;
    Ok(())
}
