//! CAN layout of joint setpoints (controller -> motor nodes) and feedback (nodes -> controller).
//!
//! The action dimensions are split over motor nodes by a table of [`NodeGroup`]s, in order:
//! node `k` of the table drives the next `channels` dimensions. Each channel travels as an
//! `i16` with its own [`ChannelScale`] (`physical = raw * scale + offset`), little-endian.
//!
//! Identifiers (11-bit standard ids), `node` in `1..=15`, `index` the frame's place within
//! the node's tick:
//!
//! | frames | id | data |
//! |---|---|---|
//! | setpoint, classic | `0x100 + node*16 + index` | `seq, ch[3i], ch[3i+1], ch[3i+2], flags` (8 bytes) |
//! | feedback, classic | `0x200 + node*16 + index` | `seq, pos[3i], pos[3i+1], pos[3i+2], status` (8 bytes) |
//! | setpoint, FD | `0x300 + node*16` | `seq, flags, ch[0..c]`, padded to a valid FD length |
//! | feedback, FD | `0x400 + node*16` | `seq, status, pos[0..c]`, padded likewise |
//!
//! Setpoints have lower ids than feedback, so they win arbitration. Unused channel slots (and
//! FD padding) are sent as zero and ignored on receipt. `seq` is the sender's rolling tick
//! counter: every frame of one tick carries the same value, and consecutive ticks differ by
//! one, so a receiver keeping one [`SequenceTracker`] per id sees every lost or repeated frame.
//!
//! `protocol/smoothrl_s1.dbc` describes the S1 frames for bus tools; a test checks it
//! against this module.
//!
//! Bus load: [`classic_frame_bits`] and [`fd_frame_bits`] count a frame's bits on the wire
//! (worst-case bit stuffing included), [`CanLayout::tick_time_ns`] and
//! [`CanLayout::bus_load_ppm`] the bus time of a tick's setpoints and feedback; WIRE.md's
//! bus-load table is theirs (a test checks it).

use core::fmt;
use core::ops::Range;

/// Data bytes of a classic CAN frame.
pub const CLASSIC_DATA_LEN: usize = 8;
/// Largest data field of a CAN FD frame.
pub const FD_MAX_DATA_LEN: usize = 64;
/// Channels in one classic frame.
pub const CLASSIC_CHANNELS_PER_FRAME: usize = 3;
/// Largest node id (ids are 4 bits; 0 is reserved).
pub const MAX_NODE_ID: u8 = 15;
/// Most node groups in one layout.
pub const MAX_NODES: usize = MAX_NODE_ID as usize;
/// Most channels on one node: what one FD frame holds after `seq` and `flags`.
pub const MAX_NODE_CHANNELS: usize = (FD_MAX_DATA_LEN - 2) / 2;
/// Base id of classic setpoint frames.
pub const SETPOINT_CLASSIC_BASE: u32 = 0x100;
/// Base id of classic feedback frames.
pub const FEEDBACK_CLASSIC_BASE: u32 = 0x200;
/// Base id of FD setpoint frames.
pub const SETPOINT_FD_BASE: u32 = 0x300;
/// Base id of FD feedback frames.
pub const FEEDBACK_FD_BASE: u32 = 0x400;

/// Setpoint flag: the node's last frame of this tick; the node may apply the set.
pub const SETPOINT_FLAG_LAST: u8 = 0x01;

/// Classic frames a node of `channels` channels uses per tick.
pub const fn classic_frames(channels: usize) -> usize {
    channels.div_ceil(CLASSIC_CHANNELS_PER_FRAME)
}

/// Data length of a node's FD frame: the smallest valid FD length for `seq`, `flags` and the
/// channels (valid lengths: 0..=8, 12, 16, 20, 24, 32, 48, 64).
pub const fn fd_data_len(channels: usize) -> usize {
    fd_data_len_for_bytes(channels.saturating_mul(2).saturating_add(2))
}

/// The smallest valid FD data length holding `bytes` bytes (64 past 64: the caller checks).
const fn fd_data_len_for_bytes(bytes: usize) -> usize {
    if bytes <= 8 {
        bytes
    } else if bytes <= 24 {
        bytes.div_ceil(4) * 4
    } else if bytes <= 32 {
        32
    } else if bytes <= 48 {
        48
    } else {
        64
    }
}

/// One CAN frame, independent of any driver (socketcan, bxCAN, ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct CanFrame {
    /// Standard (11-bit) identifier.
    pub id: u32,
    /// Data length in bytes (at most 8 classic, 64 FD).
    pub len: u8,
    /// Data; bytes past `len` are zero. (A literal 64, not `FD_MAX_DATA_LEN`: rustc 1.95
    /// hits an internal error on `CanFrame { id, ..frame }` when the array length is a path.)
    pub data: [u8; 64],
}

const _: () = assert!(FD_MAX_DATA_LEN == 64);

impl CanFrame {
    /// A frame with `len` zero data bytes.
    pub const fn zeroed(id: u32, len: u8) -> Self {
        Self {
            id,
            len,
            data: [0; FD_MAX_DATA_LEN],
        }
    }

    /// The first `len` data bytes (all 64 if `len` is out of range).
    pub fn payload(&self) -> &[u8] {
        self.data.get(..usize::from(self.len)).unwrap_or(&self.data)
    }
}

/// Classic CAN (8-byte frames, several per node) or CAN FD (one frame per node).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum CanMode {
    /// Classic CAN 2.0: 8 data bytes.
    Classic,
    /// CAN FD: up to 64 data bytes.
    Fd,
}

/// Fixed-point mapping of one channel: `physical = raw * scale + offset`, `raw: i16`.
///
/// Powers of two keep the mapping exact in `f32` and in the DBC's decimal text.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ChannelScale {
    /// Physical units per LSB (> 0).
    pub scale: f32,
    /// Physical value of raw 0.
    pub offset: f32,
}

impl ChannelScale {
    /// A mapping; checked by [`CanLayout::new`].
    pub const fn new(scale: f32, offset: f32) -> Self {
        Self { scale, offset }
    }

    /// Raw value for `physical`, rounded to nearest and saturated to the `i16` range;
    /// `None` for NaN or infinity. The flag says whether it saturated.
    pub fn to_raw(self, physical: f32) -> Option<(i16, bool)> {
        if !physical.is_finite() {
            return None;
        }
        let x = (physical - self.offset) / self.scale;
        // Round half away from zero (core has no `f32::round`); float-to-int casts saturate,
        // so even an infinite quotient (tiny scale) lands on a bound.
        let rounded = (if x >= 0.0 { x + 0.5 } else { x - 0.5 }) as i32;
        match i16::try_from(rounded) {
            Ok(raw) => Some((raw, false)),
            Err(_) if rounded > 0 => Some((i16::MAX, true)),
            Err(_) => Some((i16::MIN, true)),
        }
    }

    /// Physical value of `raw`.
    pub fn to_physical(self, raw: i16) -> f32 {
        f32::from(raw) * self.scale + self.offset
    }

    /// Smallest and largest representable physical values.
    pub fn range(self) -> (f32, f32) {
        (self.to_physical(i16::MIN), self.to_physical(i16::MAX))
    }

    const fn is_valid(self) -> bool {
        self.scale.is_finite()
            && self.scale > 0.0
            && self.offset.is_finite()
            && (self.scale * 32768.0 + self.offset).is_finite()
            && (self.offset - self.scale * 32768.0).is_finite()
    }
}

/// One motor node and how many consecutive action dimensions it drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct NodeGroup {
    /// Node id, `1..=15`.
    pub node: u8,
    /// Channels (action dimensions) on the node, `1..=31`.
    pub channels: u8,
}

/// Why a layout table is unusable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum LayoutError {
    /// No groups, or more than [`MAX_NODES`].
    GroupCount,
    /// A node id outside `1..=15`.
    NodeId(u8),
    /// Two groups share a node id.
    DuplicateNode(u8),
    /// A group with no channels or more than [`MAX_NODE_CHANNELS`].
    Channels(u8),
    /// The groups' channels do not add up to the action dimensions.
    DimsMismatch,
    /// A scale that is not finite and positive, or an offset that is not finite.
    Scale(usize),
}

/// Why frames could not be packed or decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum CanError {
    /// A value is NaN or infinite (action dimension, or channel for feedback).
    NonFinite(usize),
    /// The output cannot take all of this tick's frames; nothing was written.
    OutputFull {
        /// Frames the tick needs.
        needed: usize,
    },
    /// The node is not in the layout.
    UnknownNode(u8),
    /// Not an id of this kind of frame (or an index the node does not use).
    UnknownId(u32),
    /// Data length differs from the layout's.
    BadLength {
        /// Length the layout gives this id.
        expected: u8,
        /// Length received.
        got: u8,
    },
    /// Reserved flag or status bits are set.
    ReservedBits(u8),
    /// Feedback: the number of positions differs from the node's channels.
    ChannelCount {
        /// Channels of the node.
        expected: usize,
        /// Positions given.
        got: usize,
    },
}

impl fmt::Display for CanError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NonFinite(i) => write!(f, "value {i} is not finite"),
            Self::OutputFull { needed } => write!(f, "output cannot take {needed} frames"),
            Self::UnknownNode(n) => write!(f, "node {n} is not in the layout"),
            Self::UnknownId(id) => write!(f, "unexpected CAN id {id:#05x}"),
            Self::BadLength { expected, got } => {
                write!(f, "data length {got}, expected {expected}")
            }
            Self::ReservedBits(b) => write!(f, "reserved bits set in {b:#04x}"),
            Self::ChannelCount { expected, got } => {
                write!(f, "{got} positions for a node of {expected} channels")
            }
        }
    }
}

impl core::error::Error for CanError {}

/// Status byte of a feedback frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct NodeStatus(u8);

impl NodeStatus {
    /// The drive is enabled and following setpoints.
    pub const ENABLED: u8 = 0x01;
    /// The node has a fault (drive off or degraded).
    pub const FAULT: u8 = 0x02;
    /// A channel sits at its position limit.
    pub const AT_LIMIT: u8 = 0x04;
    /// The node detected a lost or late setpoint frame since its last feedback.
    pub const SETPOINT_LOST: u8 = 0x08;
    /// Every defined bit.
    pub const DEFINED: u8 = 0x0F;

    /// A status from its bits; `None` if reserved bits are set.
    pub const fn from_bits(bits: u8) -> Option<Self> {
        if bits & !Self::DEFINED == 0 {
            Some(Self(bits))
        } else {
            None
        }
    }

    /// The raw byte.
    pub const fn bits(self) -> u8 {
        self.0
    }

    /// Whether every bit of `flag` is set.
    pub const fn contains(self, flag: u8) -> bool {
        self.0 & flag == flag
    }
}

/// Channel values carried by one decoded frame.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Channels {
    first_dim: u8,
    count: u8,
    raw: [i16; MAX_NODE_CHANNELS],
    values: [f32; MAX_NODE_CHANNELS],
}

impl Channels {
    /// Action dimensions the values belong to.
    pub fn dims(&self) -> Range<usize> {
        let first = usize::from(self.first_dim);
        first..first + usize::from(self.count)
    }

    /// Physical values, one per dimension of [`Self::dims`].
    pub fn values(&self) -> &[f32] {
        self.values.get(..usize::from(self.count)).unwrap_or(&[])
    }

    /// Raw fixed-point values.
    pub fn raw(&self) -> &[i16] {
        self.raw.get(..usize::from(self.count)).unwrap_or(&[])
    }

    /// Writes the values to their dimensions of `target`.
    pub fn copy_into<const D: usize>(&self, target: &mut [f32; D]) {
        for (dst, src) in target
            .iter_mut()
            .skip(self.first_dim.into())
            .zip(self.values())
        {
            *dst = *src;
        }
    }
}

/// A decoded setpoint frame.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct SetpointFrame {
    /// Node the frame is for.
    pub node: u8,
    /// Classic or FD.
    pub mode: CanMode,
    /// Place of the frame in the node's tick (0 for FD).
    pub index: u8,
    /// The controller's tick counter.
    pub seq: u8,
    /// [`SETPOINT_FLAG_LAST`]: the node's last frame of this tick.
    pub last: bool,
    /// The setpoints.
    pub channels: Channels,
}

/// A decoded feedback frame.
#[derive(Debug, Clone, Copy, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct FeedbackFrame {
    /// Node the frame is from.
    pub node: u8,
    /// Classic or FD.
    pub mode: CanMode,
    /// Place of the frame in the node's tick (0 for FD).
    pub index: u8,
    /// The node's tick counter.
    pub seq: u8,
    /// Node status.
    pub status: NodeStatus,
    /// Measured positions.
    pub channels: Channels,
}

/// What was packed for one tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Packed {
    /// Frames produced.
    pub frames: usize,
    /// Channels that were out of range and sent saturated.
    pub saturated: usize,
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Kind {
    Setpoint,
    Feedback,
}

const fn base(kind: Kind, mode: CanMode) -> u32 {
    match (kind, mode) {
        (Kind::Setpoint, CanMode::Classic) => SETPOINT_CLASSIC_BASE,
        (Kind::Feedback, CanMode::Classic) => FEEDBACK_CLASSIC_BASE,
        (Kind::Setpoint, CanMode::Fd) => SETPOINT_FD_BASE,
        (Kind::Feedback, CanMode::Fd) => FEEDBACK_FD_BASE,
    }
}

/// Id of frame `index` of `node`'s setpoints.
pub const fn setpoint_id(node: u8, index: u8, mode: CanMode) -> u32 {
    base(Kind::Setpoint, mode) + (node as u32) * 16 + index as u32
}

/// Id of frame `index` of `node`'s feedback.
pub const fn feedback_id(node: u8, index: u8, mode: CanMode) -> u32 {
    base(Kind::Feedback, mode) + (node as u32) * 16 + index as u32
}

/// Map from action dimensions to motor nodes and fixed-point channels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CanLayout<const D: usize> {
    groups: [NodeGroup; MAX_NODES],
    first_dims: [u8; MAX_NODES],
    group_count: usize,
    scales: [ChannelScale; D],
}

/// Scale of the S1 arm, torso and head channels: 2^-13, range about ±4.
pub const S1_JOINT_SCALE: ChannelScale = ChannelScale::new(1.0 / 8192.0, 0.0);
/// Scale of the S1 gripper channels (opening 0..1): 2^-15 around 0.5, range -0.5..1.5.
pub const S1_GRIPPER_SCALE: ChannelScale = ChannelScale::new(1.0 / 32768.0, 0.5);

/// S1 node groups: left arm 9, right arm 9, torso 9, grippers 2 (left, right), head 2.
pub const S1_GROUPS: [NodeGroup; 5] = [
    NodeGroup {
        node: 1,
        channels: 9,
    },
    NodeGroup {
        node: 2,
        channels: 9,
    },
    NodeGroup {
        node: 3,
        channels: 9,
    },
    NodeGroup {
        node: 4,
        channels: 2,
    },
    NodeGroup {
        node: 5,
        channels: 2,
    },
];

/// Setpoint (or feedback) frames per S1 tick on classic CAN: 3 + 3 + 3 + 1 + 1.
pub const S1_CLASSIC_FRAMES: usize = 11;
/// Frames per S1 tick on CAN FD: one per node.
pub const S1_FD_FRAMES: usize = 5;

const fn s1_scales() -> [ChannelScale; 31] {
    let mut scales = [S1_JOINT_SCALE; 31];
    scales[27] = S1_GRIPPER_SCALE;
    scales[28] = S1_GRIPPER_SCALE;
    scales
}

impl CanLayout<31> {
    /// The S1 layout (nodes 1..=5, see [`S1_GROUPS`]).
    pub const S1: Self = match Self::new(&S1_GROUPS, s1_scales()) {
        Ok(layout) => layout,
        Err(_) => panic!("the S1 layout table is invalid"),
    };
}

impl Default for CanLayout<31> {
    fn default() -> Self {
        Self::S1
    }
}

impl<const D: usize> CanLayout<D> {
    /// A layout from its node table (in dimension order) and one scale per dimension,
    /// checked once so packing and decoding never have to.
    pub const fn new(groups: &[NodeGroup], scales: [ChannelScale; D]) -> Result<Self, LayoutError> {
        if groups.is_empty() || groups.len() > MAX_NODES {
            return Err(LayoutError::GroupCount);
        }
        let mut table = [NodeGroup {
            node: 0,
            channels: 0,
        }; MAX_NODES];
        let mut first_dims = [0u8; MAX_NODES];
        let mut dims = 0usize;
        let mut i = 0;
        while i < groups.len() {
            let g = groups[i];
            if g.node == 0 || g.node > MAX_NODE_ID {
                return Err(LayoutError::NodeId(g.node));
            }
            let mut j = 0;
            while j < i {
                if groups[j].node == g.node {
                    return Err(LayoutError::DuplicateNode(g.node));
                }
                j += 1;
            }
            if g.channels == 0 || g.channels as usize > MAX_NODE_CHANNELS {
                return Err(LayoutError::Channels(g.channels));
            }
            if dims > u8::MAX as usize {
                return Err(LayoutError::DimsMismatch);
            }
            table[i] = g;
            first_dims[i] = dims as u8;
            dims += g.channels as usize;
            i += 1;
        }
        if dims != D {
            return Err(LayoutError::DimsMismatch);
        }
        let mut k = 0;
        while k < D {
            if !scales[k].is_valid() {
                return Err(LayoutError::Scale(k));
            }
            k += 1;
        }
        Ok(Self {
            groups: table,
            first_dims,
            group_count: groups.len(),
            scales,
        })
    }

    /// The node table.
    pub fn groups(&self) -> &[NodeGroup] {
        self.groups.get(..self.group_count).unwrap_or(&[])
    }

    /// The scale of every dimension.
    pub fn scales(&self) -> &[ChannelScale; D] {
        &self.scales
    }

    /// Frames per tick in `mode` (setpoints and feedback alike).
    pub fn frame_count(&self, mode: CanMode) -> usize {
        match mode {
            CanMode::Classic => self
                .groups()
                .iter()
                .map(|g| classic_frames(g.channels.into()))
                .sum(),
            CanMode::Fd => self.group_count,
        }
    }

    /// The group of `node`, its position and its first dimension.
    fn group(&self, node: u8) -> Option<(NodeGroup, usize)> {
        let at = self.groups().iter().position(|g| g.node == node)?;
        let group = *self.groups.get(at)?;
        let first = usize::from(*self.first_dims.get(at)?);
        Some((group, first))
    }

    /// Dimensions driven by `node`.
    pub fn node_dims(&self, node: u8) -> Option<Range<usize>> {
        let (group, first) = self.group(node)?;
        Some(first..first + usize::from(group.channels))
    }

    /// Packs one tick of setpoints and appends its frames to `out`, all or nothing.
    ///
    /// Every value must be finite (else [`CanError::NonFinite`], nothing written); values
    /// out of a channel's range are saturated and counted.
    pub fn pack_setpoints<const M: usize>(
        &self,
        seq: u8,
        setpoints: &[f32; D],
        mode: CanMode,
        out: &mut heapless::Vec<CanFrame, M>,
    ) -> Result<Packed, CanError> {
        let needed = self.frame_count(mode);
        if out.capacity() - out.len() < needed {
            return Err(CanError::OutputFull { needed });
        }
        let mut full = false;
        let packed = self.pack_setpoints_with(seq, setpoints, mode, |frame| {
            full |= out.push(frame).is_err();
        })?;
        if full {
            return Err(CanError::OutputFull { needed });
        }
        Ok(packed)
    }

    /// As [`Self::pack_setpoints`], handing each frame to `emit` (a CAN driver's transmit
    /// queue, say). Values are checked before the first frame is emitted.
    pub fn pack_setpoints_with(
        &self,
        seq: u8,
        setpoints: &[f32; D],
        mode: CanMode,
        mut emit: impl FnMut(CanFrame),
    ) -> Result<Packed, CanError> {
        if let Some(dim) = setpoints.iter().position(|v| !v.is_finite()) {
            return Err(CanError::NonFinite(dim));
        }
        let mut packed = Packed {
            frames: 0,
            saturated: 0,
        };
        for (at, group) in self.groups().iter().enumerate() {
            let first = usize::from(self.first_dims.get(at).copied().unwrap_or(0));
            let values = setpoints
                .get(first..first + usize::from(group.channels))
                .unwrap_or(&[]);
            let scales = self
                .scales
                .get(first..first + usize::from(group.channels))
                .unwrap_or(&[]);
            let p = pack_node(
                Kind::Setpoint,
                group.node,
                seq,
                values,
                scales,
                mode,
                &mut emit,
            )?;
            packed.frames += p.frames;
            packed.saturated += p.saturated;
        }
        Ok(packed)
    }

    /// Packs one tick of `node`'s measured positions (the node's side of the bus, and the
    /// simulator's), handing each frame to `emit`.
    pub fn pack_feedback(
        &self,
        node: u8,
        seq: u8,
        status: NodeStatus,
        positions: &[f32],
        mode: CanMode,
        mut emit: impl FnMut(CanFrame),
    ) -> Result<Packed, CanError> {
        let (group, first) = self.group(node).ok_or(CanError::UnknownNode(node))?;
        let channels = usize::from(group.channels);
        if positions.len() != channels {
            return Err(CanError::ChannelCount {
                expected: channels,
                got: positions.len(),
            });
        }
        if let Some(i) = positions.iter().position(|v| !v.is_finite()) {
            return Err(CanError::NonFinite(i));
        }
        let scales = self.scales.get(first..first + channels).unwrap_or(&[]);
        pack_node(
            Kind::Feedback,
            node,
            seq,
            positions,
            scales,
            mode,
            &mut |mut frame: CanFrame| {
                let status_at = match mode {
                    CanMode::Classic => CLASSIC_DATA_LEN - 1,
                    CanMode::Fd => 1,
                };
                if let Some(b) = frame.data.get_mut(status_at) {
                    *b = status.bits();
                }
                emit(frame);
            },
        )
    }

    /// Decodes a setpoint frame (the motor node's side).
    pub fn decode_setpoint(&self, frame: &CanFrame) -> Result<SetpointFrame, CanError> {
        let d = self.decode(Kind::Setpoint, frame)?;
        if d.flags & !SETPOINT_FLAG_LAST != 0 {
            return Err(CanError::ReservedBits(d.flags));
        }
        Ok(SetpointFrame {
            node: d.node,
            mode: d.mode,
            index: d.index,
            seq: d.seq,
            last: d.flags & SETPOINT_FLAG_LAST != 0,
            channels: d.channels,
        })
    }

    /// Decodes a feedback frame (the controller's side).
    pub fn decode_feedback(&self, frame: &CanFrame) -> Result<FeedbackFrame, CanError> {
        let d = self.decode(Kind::Feedback, frame)?;
        let status = NodeStatus::from_bits(d.flags).ok_or(CanError::ReservedBits(d.flags))?;
        Ok(FeedbackFrame {
            node: d.node,
            mode: d.mode,
            index: d.index,
            seq: d.seq,
            status,
            channels: d.channels,
        })
    }

    fn decode(&self, kind: Kind, frame: &CanFrame) -> Result<Decoded, CanError> {
        let id = frame.id;
        let unknown = CanError::UnknownId(id);
        let mode = if id & !0xFF == base(kind, CanMode::Classic) {
            CanMode::Classic
        } else if id & !0xFF == base(kind, CanMode::Fd) {
            CanMode::Fd
        } else {
            return Err(unknown);
        };
        // Both fit a u8: masked to 4 bits.
        let node = ((id >> 4) & 0xF) as u8;
        let index = (id & 0xF) as u8;
        let (group, first) = self.group(node).ok_or(CanError::UnknownNode(node))?;
        let channels = usize::from(group.channels);
        let (expected_len, flags_at, data_at, first_channel, count) = match mode {
            CanMode::Classic => {
                let first_channel = usize::from(index) * CLASSIC_CHANNELS_PER_FRAME;
                if first_channel >= channels {
                    return Err(unknown);
                }
                let count = (channels - first_channel).min(CLASSIC_CHANNELS_PER_FRAME);
                (
                    CLASSIC_DATA_LEN,
                    CLASSIC_DATA_LEN - 1,
                    1,
                    first_channel,
                    count,
                )
            }
            CanMode::Fd => {
                if index != 0 {
                    return Err(unknown);
                }
                (fd_data_len(channels), 1, 2, 0, channels)
            }
        };
        // expected_len <= 64.
        let expected = expected_len as u8;
        if frame.len != expected {
            return Err(CanError::BadLength {
                expected,
                got: frame.len,
            });
        }
        let data = frame.payload();
        let seq = data.first().copied().ok_or(unknown)?;
        let flags = data.get(flags_at).copied().ok_or(unknown)?;
        let dim0 = first + first_channel;
        let scales = self.scales.get(dim0..dim0 + count).ok_or(unknown)?;
        let bytes = data.get(data_at..data_at + 2 * count).ok_or(unknown)?;
        let mut out = Channels {
            // dim0 < D <= 255 * ... checked at construction: first dims fit a u8.
            first_dim: u8::try_from(dim0).map_err(|_| unknown)?,
            count: u8::try_from(count).map_err(|_| unknown)?,
            raw: [0; MAX_NODE_CHANNELS],
            values: [0.0; MAX_NODE_CHANNELS],
        };
        for (((pair, scale), raw), value) in bytes
            .chunks_exact(2)
            .zip(scales)
            .zip(out.raw.iter_mut())
            .zip(out.values.iter_mut())
        {
            let r = i16::from_le_bytes([
                pair.first().copied().unwrap_or(0),
                pair.get(1).copied().unwrap_or(0),
            ]);
            *raw = r;
            *value = scale.to_physical(r);
        }
        Ok(Decoded {
            node,
            mode,
            index,
            seq,
            flags,
            channels: out,
        })
    }
}

struct Decoded {
    node: u8,
    mode: CanMode,
    index: u8,
    seq: u8,
    flags: u8,
    channels: Channels,
}

/// Emits the frames of one node; `values` and `scales` are the node's, checked finite.
fn pack_node(
    kind: Kind,
    node: u8,
    seq: u8,
    values: &[f32],
    scales: &[ChannelScale],
    mode: CanMode,
    emit: &mut impl FnMut(CanFrame),
) -> Result<Packed, CanError> {
    let mut saturated = 0;
    let mut put = |dst: &mut [u8], value: f32, scale: ChannelScale, channel: usize| {
        let (raw, sat) = scale.to_raw(value).ok_or(CanError::NonFinite(channel))?;
        saturated += usize::from(sat);
        dst.copy_from_slice(&raw.to_le_bytes());
        Ok::<(), CanError>(())
    };
    let id_base = base(kind, mode) + u32::from(node) * 16;
    match mode {
        CanMode::Classic => {
            let frames = classic_frames(values.len());
            for index in 0..frames {
                // index < 16: the layout allows at most 31 channels (11 frames).
                let mut frame = CanFrame::zeroed(id_base + index as u32, CLASSIC_DATA_LEN as u8);
                frame.data[0] = seq;
                let first = index * CLASSIC_CHANNELS_PER_FRAME;
                let chans = values
                    .iter()
                    .zip(scales)
                    .enumerate()
                    .skip(first)
                    .take(CLASSIC_CHANNELS_PER_FRAME);
                for (slot, (channel, (&value, &scale))) in chans.enumerate() {
                    let at = 1 + 2 * slot;
                    if let Some(dst) = frame.data.get_mut(at..at + 2) {
                        put(dst, value, scale, channel)?;
                    }
                }
                if kind == Kind::Setpoint && index + 1 == frames {
                    frame.data[CLASSIC_DATA_LEN - 1] = SETPOINT_FLAG_LAST;
                }
                emit(frame);
            }
            Ok(Packed { frames, saturated })
        }
        CanMode::Fd => {
            // fd_data_len <= 64 for the at most 31 channels a layout allows.
            let mut frame = CanFrame::zeroed(id_base, fd_data_len(values.len()) as u8);
            frame.data[0] = seq;
            if kind == Kind::Setpoint {
                frame.data[1] = SETPOINT_FLAG_LAST;
            }
            for (channel, (&value, &scale)) in values.iter().zip(scales).enumerate() {
                let at = 2 + 2 * channel;
                if let Some(dst) = frame.data.get_mut(at..at + 2) {
                    put(dst, value, scale, channel)?;
                }
            }
            emit(frame);
            Ok(Packed {
                frames: 1,
                saturated,
            })
        }
    }
}

/// Bit stuffing counted by [`classic_frame_bits`] and [`fd_frame_bits`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Stuffing {
    /// No dynamic stuff bits (the shortest the frame can be; CAN FD's fixed stuff bits in
    /// the CRC field are still counted, they are always sent).
    None,
    /// The most dynamic stuff bits any identifier and data can need: after the first five
    /// bits of the stuffed region, one every four, `floor((g - 1) / 4)` for a stuffed region
    /// of `g` bits.
    WorstCase,
}

/// Bits of one frame on the wire, by the bit rate they are sent at.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct FrameBits {
    /// Bits at the nominal (arbitration) bit rate: all of a classic frame.
    pub nominal: u32,
    /// Bits at the data bit rate (CAN FD with bit rate switch; zero for classic frames).
    pub data: u32,
}

impl FrameBits {
    /// Every bit of the frame, whatever its rate.
    pub const fn total(self) -> u32 {
        self.nominal + self.data
    }

    /// Time the frame occupies the bus at `rates`, in nanoseconds, rounded up; `None` for a
    /// zero bit rate.
    pub const fn time_ns(self, rates: BitRates) -> Option<u64> {
        let (Some(nominal), Some(data)) = (
            bits_time_ns(self.nominal, rates.nominal_bps),
            bits_time_ns(self.data, rates.data_bps),
        ) else {
            return None;
        };
        nominal.checked_add(data)
    }
}

/// `ceil(bits * 1e9 / bps)`; a rate of zero is `None` unless there are no bits.
const fn bits_time_ns(bits: u32, bps: u32) -> Option<u64> {
    if bits == 0 {
        return Some(0);
    }
    if bps == 0 {
        return None;
    }
    // bits < 2^32 and 1e9 < 2^30: the product fits a u64.
    Some((bits as u64 * 1_000_000_000).div_ceil(bps as u64))
}

/// Bit rates of a bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct BitRates {
    /// Nominal (arbitration) bit rate, bits per second.
    pub nominal_bps: u32,
    /// Data-phase bit rate of CAN FD frames with bit rate switch, bits per second (unused
    /// by classic frames).
    pub data_bps: u32,
}

impl BitRates {
    /// Classic CAN at `bps` (data phase at the same rate).
    pub const fn classic(bps: u32) -> Self {
        Self {
            nominal_bps: bps,
            data_bps: bps,
        }
    }

    /// CAN FD with bit rate switch: `nominal_bps` arbitration, `data_bps` data phase.
    pub const fn fd(nominal_bps: u32, data_bps: u32) -> Self {
        Self {
            nominal_bps,
            data_bps,
        }
    }
}

/// Worst-case dynamic stuff bits in a stuffed region of `bits` bits.
const fn worst_stuff_bits(bits: u32) -> u32 {
    bits.saturating_sub(1) / 4
}

/// Bits on the wire of a classic base frame (11-bit id) with `len` data bytes, interframe
/// space included; `None` past 8 bytes.
///
/// `SOF 1, id 11, RTR 1, IDE 1, r0 1, DLC 4, data 8·len, CRC 15` is the stuffed region
/// (`34 + 8·len` bits), then `CRC delimiter 1, ACK 2, EOF 7, intermission 3`: `47 + 8·len`
/// bits without stuffing, plus at most `floor((34 + 8·len - 1) / 4)` stuff bits (135 bits
/// for 8 bytes).
pub const fn classic_frame_bits(len: usize, stuffing: Stuffing) -> Option<FrameBits> {
    if len > CLASSIC_DATA_LEN {
        return None;
    }
    // len <= 8.
    let data = 8 * len as u32;
    let stuff = match stuffing {
        Stuffing::None => 0,
        Stuffing::WorstCase => worst_stuff_bits(34 + data),
    };
    Some(FrameBits {
        nominal: 47 + data + stuff,
        data: 0,
    })
}

/// Bits on the wire of a CAN FD base frame (11-bit id, bit rate switch on) with `len` data
/// bytes, interframe space included; `None` unless `len` is a valid FD length.
///
/// Nominal rate: `SOF 1, id 11, RRS 1, IDE 1, FDF 1, res 1, BRS 1` and `CRC delimiter 1,
/// ACK 2, EOF 7, intermission 3`: 30 bits (the BRS and CRC delimiter bits switch rate at
/// their sample points; both are counted whole at the slower rate). Data rate: `ESI 1,
/// DLC 4, data 8·len`, the stuff count (4 bits), the CRC (17 bits up to 16 data bytes, 21
/// above) and the fixed stuff bits of the CRC field, one before its first bit and one after
/// every fourth (6 with CRC-17, 7 with CRC-21). Dynamic stuffing covers SOF to the end of
/// the data (`22 + 8·len` bits): at most `floor((22 + 8·len - 1) / 4)` stuff bits, of which
/// at most 4 fall in the 17 nominal-rate bits; the worst case counts 4 there and the rest
/// at the data rate.
pub const fn fd_frame_bits(len: usize, stuffing: Stuffing) -> Option<FrameBits> {
    if len > FD_MAX_DATA_LEN || fd_data_len_for_bytes(len) != len {
        return None;
    }
    // len <= 64.
    let data = 8 * len as u32;
    let (crc, fixed_stuff) = if len <= 16 { (17, 6) } else { (21, 7) };
    let (nominal_stuff, data_stuff) = match stuffing {
        Stuffing::None => (0, 0),
        Stuffing::WorstCase => {
            let all = worst_stuff_bits(22 + data);
            let nominal = worst_stuff_bits(17);
            (nominal, all - nominal)
        }
    };
    Some(FrameBits {
        nominal: 30 + nominal_stuff,
        data: 5 + data + 4 + crc + fixed_stuff + data_stuff,
    })
}

/// One node's frames per tick in `mode`: the bits of each and how many.
fn node_frame_bits(
    group: NodeGroup,
    mode: CanMode,
    stuffing: Stuffing,
) -> Option<(FrameBits, usize)> {
    let channels = usize::from(group.channels);
    match mode {
        CanMode::Classic => Some((
            classic_frame_bits(CLASSIC_DATA_LEN, stuffing)?,
            classic_frames(channels),
        )),
        CanMode::Fd => Some((fd_frame_bits(fd_data_len(channels), stuffing)?, 1)),
    }
}

impl<const D: usize> CanLayout<D> {
    /// Bits on the wire of one tick's frames in one direction (the setpoints; the feedback
    /// frames have the same lengths), summed by bit rate.
    pub fn tick_bits(&self, mode: CanMode, stuffing: Stuffing) -> Option<FrameBits> {
        let mut sum = FrameBits {
            nominal: 0,
            data: 0,
        };
        for group in self.groups() {
            let (bits, frames) = node_frame_bits(*group, mode, stuffing)?;
            let frames = u32::try_from(frames).ok()?;
            sum.nominal = sum.nominal.checked_add(bits.nominal.checked_mul(frames)?)?;
            sum.data = sum.data.checked_add(bits.data.checked_mul(frames)?)?;
        }
        Some(sum)
    }

    /// Bus time of one tick in both directions (setpoints and feedback), nanoseconds.
    pub fn tick_time_ns(&self, mode: CanMode, rates: BitRates, stuffing: Stuffing) -> Option<u64> {
        let mut time = 0u64;
        for group in self.groups() {
            let (bits, frames) = node_frame_bits(*group, mode, stuffing)?;
            let frames = u64::try_from(frames).ok()?;
            // Setpoints and feedback: the same frames twice.
            let node = bits.time_ns(rates)?.checked_mul(frames)?.checked_mul(2)?;
            time = time.checked_add(node)?;
        }
        Some(time)
    }

    /// Bus load of setpoints and feedback at `servo_hz` ticks a second, in parts per
    /// million of the bus time (above 1 000 000: the bus cannot carry it), rounded up.
    pub fn bus_load_ppm(
        &self,
        mode: CanMode,
        rates: BitRates,
        servo_hz: u32,
        stuffing: Stuffing,
    ) -> Option<u64> {
        let per_second_ns = self
            .tick_time_ns(mode, rates, stuffing)?
            .checked_mul(u64::from(servo_hz))?;
        // ns per second / 1e9 * 1e6.
        Some(per_second_ns.div_ceil(1_000))
    }
}

/// How a received sequence number relates to the previous one on the same id.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum SeqClass {
    /// The first frame seen (or the first after a reset).
    First,
    /// The expected next number.
    Next,
    /// The same number as the last frame: a repeat (or 255 lost, indistinguishably).
    Repeated,
    /// This many frames were lost in between (1..=254).
    Gap(u8),
}

/// Classifies the rolling `u8` sequence numbers of one CAN id.
///
/// CAN keeps the order of frames of one id, so a number other than last + 1 is a loss
/// (or a repeat), never a reordering.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct SequenceTracker {
    last: Option<u8>,
}

impl SequenceTracker {
    /// A tracker that has seen nothing.
    pub const fn new() -> Self {
        Self { last: None }
    }

    /// Classifies `seq` and remembers it (a repeat changes nothing).
    pub fn observe(&mut self, seq: u8) -> SeqClass {
        let class = match self.last {
            None => SeqClass::First,
            Some(last) => match seq.wrapping_sub(last) {
                0 => SeqClass::Repeated,
                1 => SeqClass::Next,
                d => SeqClass::Gap(d - 1),
            },
        };
        self.last = Some(seq);
        class
    }

    /// The last number seen.
    pub const fn last(&self) -> Option<u8> {
        self.last
    }

    /// Forgets the history (after a bus-off, say).
    pub fn reset(&mut self) {
        self.last = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn s1_frame_counts() {
        assert_eq!(
            CanLayout::S1.frame_count(CanMode::Classic),
            S1_CLASSIC_FRAMES
        );
        assert_eq!(CanLayout::S1.frame_count(CanMode::Fd), S1_FD_FRAMES);
        assert_eq!(CanLayout::S1.node_dims(4), Some(27..29));
    }

    #[test]
    fn fd_lengths_are_valid_dlcs() {
        assert_eq!(fd_data_len(2), 6);
        assert_eq!(fd_data_len(3), 8);
        assert_eq!(fd_data_len(4), 12);
        assert_eq!(fd_data_len(9), 20);
        assert_eq!(fd_data_len(11), 24);
        assert_eq!(fd_data_len(12), 32);
        assert_eq!(fd_data_len(23), 48);
        assert_eq!(fd_data_len(31), 64);
    }

    #[test]
    fn layout_rejects_bad_tables() {
        let s = [S1_JOINT_SCALE; 4];
        let g = |node, channels| NodeGroup { node, channels };
        assert_eq!(CanLayout::new(&[], s), Err(LayoutError::GroupCount));
        assert_eq!(CanLayout::new(&[g(0, 4)], s), Err(LayoutError::NodeId(0)));
        assert_eq!(CanLayout::new(&[g(16, 4)], s), Err(LayoutError::NodeId(16)));
        assert_eq!(
            CanLayout::new(&[g(1, 2), g(1, 2)], s),
            Err(LayoutError::DuplicateNode(1))
        );
        assert_eq!(
            CanLayout::new(&[g(1, 0), g(2, 4)], s),
            Err(LayoutError::Channels(0))
        );
        assert_eq!(
            CanLayout::new(&[g(1, 3)], s),
            Err(LayoutError::DimsMismatch)
        );
        let mut bad = s;
        bad[2] = ChannelScale::new(0.0, 0.0);
        assert_eq!(CanLayout::new(&[g(1, 4)], bad), Err(LayoutError::Scale(2)));
        bad[2] = ChannelScale::new(1.0, f32::NAN);
        assert_eq!(CanLayout::new(&[g(1, 4)], bad), Err(LayoutError::Scale(2)));
    }

    #[test]
    fn sequence_tracker_classifies_and_wraps() {
        let mut t = SequenceTracker::new();
        assert_eq!(t.observe(254), SeqClass::First);
        assert_eq!(t.observe(255), SeqClass::Next);
        assert_eq!(t.observe(0), SeqClass::Next);
        assert_eq!(t.observe(0), SeqClass::Repeated);
        assert_eq!(t.observe(3), SeqClass::Gap(2));
        assert_eq!(t.observe(2), SeqClass::Gap(254));
        t.reset();
        assert_eq!(t.observe(9), SeqClass::First);
    }

    #[test]
    fn classic_frame_bits_by_hand() {
        // 8 bytes: 47 + 64 = 111 bits; stuffed region 34 + 64 = 98 bits, at most
        // floor(97 / 4) = 24 stuff bits: the textbook 135.
        let worst = FrameBits {
            nominal: 135,
            data: 0,
        };
        assert_eq!(
            classic_frame_bits(8, Stuffing::None),
            Some(FrameBits {
                nominal: 111,
                data: 0
            })
        );
        assert_eq!(classic_frame_bits(8, Stuffing::WorstCase), Some(worst));
        // No data: 47 bits, floor(33 / 4) = 8 stuff bits.
        assert_eq!(
            classic_frame_bits(0, Stuffing::WorstCase).map(FrameBits::total),
            Some(55)
        );
        assert_eq!(classic_frame_bits(9, Stuffing::None), None);
        // 135 bits at 1 Mbit/s: 135 µs; at 500 kbit/s, 270 µs.
        assert_eq!(worst.time_ns(BitRates::classic(1_000_000)), Some(135_000));
        assert_eq!(worst.time_ns(BitRates::classic(500_000)), Some(270_000));
        assert_eq!(worst.time_ns(BitRates::classic(0)), None);
    }

    #[test]
    fn fd_frame_bits_by_hand() {
        // 20 bytes (an S1 arm node): CRC-21 with 7 fixed stuff bits. Data phase: ESI 1 +
        // DLC 4 + 160 + stuff count 4 + CRC 21 + 7 = 197 bits. Dynamic stuffing over
        // 22 + 160 = 182 bits: floor(181 / 4) = 45, 4 of them in the 17 arbitration bits.
        let worst = FrameBits {
            nominal: 34,
            data: 238,
        };
        assert_eq!(fd_frame_bits(20, Stuffing::WorstCase), Some(worst));
        assert_eq!(
            fd_frame_bits(20, Stuffing::None),
            Some(FrameBits {
                nominal: 30,
                data: 197
            })
        );
        // 1 / 5 Mbit/s: 34 µs + 238 · 200 ns.
        assert_eq!(
            worst.time_ns(BitRates::fd(1_000_000, 5_000_000)),
            Some(81_600)
        );
        // 6 bytes (grippers, head): CRC-17 with 6 fixed stuff bits, 5 + 48 + 4 + 17 + 6 = 80;
        // floor((22 + 48 - 1) / 4) = 17 stuff bits, 13 in the data phase.
        assert_eq!(
            fd_frame_bits(6, Stuffing::WorstCase),
            Some(FrameBits {
                nominal: 34,
                data: 93
            })
        );
        // 16 bytes is the last length with CRC-17, 64 the longest frame.
        assert_eq!(
            fd_frame_bits(16, Stuffing::None).map(|b| b.data),
            Some(5 + 128 + 4 + 17 + 6)
        );
        assert_eq!(
            fd_frame_bits(64, Stuffing::None).map(|b| b.data),
            Some(5 + 512 + 4 + 21 + 7)
        );
        for invalid in [9, 13, 25, 33, 49, 65] {
            assert_eq!(fd_frame_bits(invalid, Stuffing::None), None, "{invalid}");
        }
    }

    #[test]
    fn s1_bus_load() {
        let s1 = CanLayout::S1;
        // Classic: 11 frames of 135 bits each way, 2 970 µs a tick at 1 Mbit/s.
        let classic = BitRates::classic(1_000_000);
        let worst = Stuffing::WorstCase;
        assert_eq!(
            s1.tick_bits(CanMode::Classic, worst),
            Some(FrameBits {
                nominal: 11 * 135,
                data: 0
            })
        );
        assert_eq!(
            s1.tick_time_ns(CanMode::Classic, classic, worst),
            Some(2_970_000)
        );
        // 600 ticks a second need 1.782 s of bus time a second.
        assert_eq!(
            s1.bus_load_ppm(CanMode::Classic, classic, 600, worst),
            Some(1_782_000)
        );
        // FD at 1 / 5 Mbit/s: three 20-byte frames (81.6 µs) and two 6-byte ones
        // (34 µs + 93 · 200 ns = 52.6 µs) each way: 700 µs a tick, 42 % at 600 Hz.
        let fd = BitRates::fd(1_000_000, 5_000_000);
        assert_eq!(s1.tick_time_ns(CanMode::Fd, fd, worst), Some(700_000));
        assert_eq!(s1.bus_load_ppm(CanMode::Fd, fd, 600, worst), Some(420_000));
        assert_eq!(
            s1.bus_load_ppm(CanMode::Fd, fd, 1_000, worst),
            Some(700_000)
        );
    }

    #[test]
    fn saturates_and_rounds() {
        let s = S1_JOINT_SCALE;
        assert_eq!(s.to_raw(100.0), Some((i16::MAX, true)));
        assert_eq!(s.to_raw(-100.0), Some((i16::MIN, true)));
        assert_eq!(s.to_raw(1.0), Some((8192, false)));
        assert_eq!(s.to_raw(f32::NAN), None);
        assert_eq!(s.to_raw(f32::INFINITY), None);
        assert_eq!(S1_GRIPPER_SCALE.to_raw(0.5), Some((0, false)));
        assert_eq!(S1_GRIPPER_SCALE.to_raw(1.0), Some((16384, false)));
    }
}
