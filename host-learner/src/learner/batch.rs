//! A training batch: the fields of Algorithm 1's transitions as tensors on the trainable
//! action dims.

use super::config::Shapes;
use super::error::{LearnerError, Result};
use super::nets::CriticArgs;
use super::rng::LearnerRng;
use super::transition::Transition;
use tch::{Device, Kind, Tensor};

/// `B` transitions as tensors; action tensors are `[B, frames, A]` over the trainable dims.
#[derive(Debug)]
pub struct Batch {
    /// RL token `z_t`, `[B, Z]`.
    pub z: Tensor,
    /// State `s_t`, `[B, S]`.
    pub state: Tensor,
    /// Executed committed region `ã[0,n)`, `[B, n, A]`.
    pub committed: Tensor,
    /// Executed actions of the execution region `a[n,2n)`, `[B, n, A]`.
    pub executed: Tensor,
    /// BC target `a_target[0,2n)`, `[B, 2n, A]`.
    pub target: Tensor,
    /// Reference chunk `ā[0,2n)` the actor saw at `s_t`, `[B, 2n, A]`.
    pub reference: Tensor,
    /// Discounted reward over the span, `[B, 1]`.
    pub reward: Tensor,
    /// `z_{t+2n}`, `[B, Z]`.
    pub next_z: Tensor,
    /// `s_{t+2n}`, `[B, S]`.
    pub next_state: Tensor,
    /// `ā_{t+2n}[0,2n)`, `[B, 2n, A]`.
    pub next_reference: Tensor,
    /// Committed region of the next decision `ã'[0,n)`, `[B, n, A]`.
    pub next_committed: Tensor,
    /// 1 where the transition ends its episode, `[B, 1]`.
    pub done: Tensor,
    /// 1 where the operator intervened on the chunk (its `executed` frames are the
    /// operator's), `[B, 1]`.
    pub intervened: Tensor,
}

impl Batch {
    /// The critics' arguments for this batch's own decisions (the replay's committed and
    /// executed frames, measured from its reference).
    pub fn critic_args(&self) -> CriticArgs<'_> {
        CriticArgs {
            z: &self.z,
            state: &self.state,
            committed: &self.committed,
            executed: &self.executed,
            reference: &self.reference,
        }
    }

    /// Transitions in the batch.
    pub fn size(&self) -> i64 {
        self.z.size()[0]
    }

    /// Stacks full-width transitions into tensors on `device`, keeping only the trainable
    /// action dims.
    pub fn from_transitions(shapes: &Shapes, rows: &[Transition], device: Device) -> Result<Self> {
        if rows.is_empty() {
            return Err(LearnerError::Shape {
                what: "batch".to_owned(),
                expected: 1,
                actual: 0,
            });
        }
        for row in rows {
            row.check(shapes)?;
        }
        let b = rows.len() as i64;
        let n = shapes.region_frames as i64;
        let a = shapes.trainable() as i64;
        let flat = |f: &dyn Fn(&Transition) -> &[f32]| -> Vec<f32> {
            rows.iter().flat_map(|r| f(r).iter().copied()).collect()
        };
        let actions = |f: &dyn Fn(&Transition) -> &[f32], frames: i64| -> Tensor {
            let values: Vec<f32> = rows
                .iter()
                .flat_map(|r| select_dims(f(r), shapes))
                .collect();
            to(Tensor::from_slice(&values).reshape([b, frames, a]), device)
        };
        let column = |values: Vec<f32>, width: usize| {
            to(
                Tensor::from_slice(&values).reshape([b, width as i64]),
                device,
            )
        };
        Ok(Self {
            z: column(flat(&|r| &r.z), shapes.z_dim),
            state: column(flat(&|r| &r.state), shapes.state_dim),
            committed: actions(&|r| &r.committed, n),
            executed: actions(&|r| &r.executed, n),
            target: actions(&|r| &r.target, 2 * n),
            reference: actions(&|r| &r.reference, 2 * n),
            reward: column(rows.iter().map(|r| r.reward).collect(), 1),
            next_z: column(flat(&|r| &r.next_z), shapes.z_dim),
            next_state: column(flat(&|r| &r.next_state), shapes.state_dim),
            next_reference: actions(&|r| &r.next_reference, 2 * n),
            next_committed: actions(&|r| &r.next_committed, n),
            done: column(
                rows.iter().map(|r| f32::from(u8::from(r.done))).collect(),
                1,
            ),
            intervened: column(
                rows.iter()
                    .map(|r| f32::from(u8::from(r.intervened)))
                    .collect(),
                1,
            ),
        })
    }

    /// A batch of random values of the right shapes (benchmarks and tests): rewards in
    /// {0, 1}, about one transition in ten terminal and another one in ten intervened.
    pub fn synthetic(shapes: &Shapes, size: usize, rng: &mut LearnerRng, device: Device) -> Self {
        let b = size as i64;
        let n = shapes.region_frames as i64;
        let a = shapes.trainable() as i64;
        let mut normal = |dims: &[i64], scale: f64| {
            let count = dims.iter().product::<i64>() as usize;
            let mut values = vec![0f32; count];
            rng.fill_normal(&mut values);
            to(Tensor::from_slice(&values).reshape(dims) * scale, device)
        };
        let z = normal(&[b, shapes.z_dim as i64], 1.0);
        let state = normal(&[b, shapes.state_dim as i64], 1.0);
        let reference = normal(&[b, 2 * n, a], 0.3);
        let committed = reference.narrow(1, 0, n) + normal(&[b, n, a], 0.01);
        let executed = reference.narrow(1, n, n) + normal(&[b, n, a], 0.01);
        let target = reference.copy();
        let next_z = normal(&[b, shapes.z_dim as i64], 1.0);
        let next_state = normal(&[b, shapes.state_dim as i64], 1.0);
        let next_reference = normal(&[b, 2 * n, a], 0.3);
        let next_committed = next_reference.narrow(1, 0, n).copy();
        let coin = normal(&[b, 1], 1.0);
        let reward = coin.gt(0.0).to_kind(Kind::Float);
        let done = coin.gt(1.28).to_kind(Kind::Float);
        // From the same draw, so the batch's other values stay as they were.
        let intervened = coin.lt(-1.28).to_kind(Kind::Float);
        Self {
            z,
            state,
            committed,
            executed,
            target,
            reference,
            reward,
            next_z,
            next_state,
            next_reference,
            next_committed,
            done,
            intervened,
        }
    }
}

fn to(t: Tensor, device: Device) -> Tensor {
    if device == Device::Cpu {
        t
    } else {
        t.to_device(device)
    }
}

/// The trainable dims of each frame of a full-width `[frames × action_dim]` action block.
fn select_dims<'a>(values: &'a [f32], shapes: &'a Shapes) -> impl Iterator<Item = f32> + 'a {
    values
        .chunks_exact(shapes.action_dim)
        .flat_map(move |frame| shapes.trainable_dims.iter().map(move |&d| frame[d]))
}
