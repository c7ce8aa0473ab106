//! Packs each servo tick's setpoints into CAN frames with the protocol's layout.

use crate::reject::SetupError;
use protocol::can::{CanError, CanFrame, CanLayout, CanMode, Packed};

/// Default capacity of one tick's frames: the S1 layout needs 11 classic or 5 FD frames.
pub const DEFAULT_CAN_FRAMES: usize = 16;

/// One tick's setpoint frames, rebuilt every tick; `seq` rolls by one per tick so the
/// motor nodes see every lost or repeated tick.
#[derive(Debug, Clone)]
pub struct CanOutput<const D: usize, const F: usize = DEFAULT_CAN_FRAMES> {
    layout: CanLayout<D>,
    mode: CanMode,
    seq: u8,
    frames: heapless::Vec<CanFrame, F>,
}

impl<const D: usize, const F: usize> CanOutput<D, F> {
    /// An output for `layout` in `mode`; fails if one tick's frames exceed `F`.
    pub fn new(layout: CanLayout<D>, mode: CanMode) -> Result<Self, SetupError> {
        let needed = layout.frame_count(mode);
        if needed > F {
            return Err(SetupError::CanCapacity {
                needed,
                capacity: F,
            });
        }
        Ok(Self {
            layout,
            mode,
            seq: 0,
            frames: heapless::Vec::new(),
        })
    }

    /// Replaces the frames with those of `setpoints` under the next `seq`.
    pub fn pack(&mut self, setpoints: &[f32; D]) -> Result<Packed, CanError> {
        self.frames.clear();
        let packed = self
            .layout
            .pack_setpoints(self.seq, setpoints, self.mode, &mut self.frames);
        self.seq = self.seq.wrapping_add(1);
        packed
    }

    /// The frames of the last tick, in transmit order.
    pub fn frames(&self) -> &[CanFrame] {
        &self.frames
    }

    /// The layout.
    pub fn layout(&self) -> &CanLayout<D> {
        &self.layout
    }

    /// Classic or FD.
    pub fn mode(&self) -> CanMode {
        self.mode
    }
}

#[cfg(feature = "defmt")]
impl<const D: usize, const F: usize> defmt::Format for CanOutput<D, F> {
    fn format(&self, f: defmt::Formatter<'_>) {
        defmt::write!(
            f,
            "CanOutput {{ mode: {}, seq: {}, frames: {} }}",
            self.mode,
            self.seq,
            self.frames.len()
        );
    }
}
