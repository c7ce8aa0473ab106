//! The loop configuration both sides agree on at connect time.

use serde::{Deserialize, Serialize};

/// Timing and shape of the asynchronous chunked loop (the timing model, `docs/timing.md`).
///
/// The defaults are the Astribot S1 reference platform of the method paper: a 31-dim action
/// at 30 Hz, a latency budget of `n = 6` frames (200 ms) and a base chunk horizon `H = 32`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct LoopConfig {
    /// Action dimensions per frame.
    pub action_dims: u16,
    /// Control frame rate in Hz.
    pub frame_rate_hz: u16,
    /// Latency budget `n` in frames: a chunk is requested `n` frames before its handover.
    pub budget_frames: u16,
    /// Chunk horizon `H` in frames emitted by the base policy.
    pub horizon_frames: u16,
}

impl LoopConfig {
    /// The paper's S1 configuration.
    pub const S1: Self = crate::s1::LOOP;

    /// Checks the invariants the executor relies on, once, so nothing later has to.
    pub fn validate(&self) -> Result<(), ConfigError> {
        if self.action_dims == 0 {
            return Err(ConfigError::NoActionDims);
        }
        if self.frame_rate_hz == 0 {
            return Err(ConfigError::ZeroFrameRate);
        }
        if self.budget_frames == 0 {
            return Err(ConfigError::ZeroBudget);
        }
        // The committed and execution regions each take one budget: H >= 2n.
        if u32::from(self.horizon_frames) < 2 * u32::from(self.budget_frames) {
            return Err(ConfigError::HorizonShorterThanTwoBudgets);
        }
        Ok(())
    }
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self::S1
    }
}

/// Why a [`LoopConfig`] cannot drive the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum ConfigError {
    /// `action_dims` is zero.
    NoActionDims,
    /// `frame_rate_hz` is zero.
    ZeroFrameRate,
    /// `budget_frames` is zero.
    ZeroBudget,
    /// `horizon_frames < 2 * budget_frames`: no room for the committed and execution regions.
    HorizonShorterThanTwoBudgets,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn s1_is_valid() {
        assert_eq!(LoopConfig::S1.validate(), Ok(()));
    }

    #[test]
    fn horizon_must_hold_two_budgets() {
        let config = LoopConfig {
            horizon_frames: 11,
            ..LoopConfig::S1
        };
        assert_eq!(
            config.validate(),
            Err(ConfigError::HorizonShorterThanTwoBudgets)
        );
    }
}
