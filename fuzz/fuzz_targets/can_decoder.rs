//! The CAN decoders never panic on any id, length or data, and every value they accept packs
//! back to the same raw fixed-point value (the fixed-point mapping is exact both ways).
#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::can::{CanFrame, CanLayout};

fuzz_target!(|data: &[u8]| {
    let Some((head, body)) = data.split_at_checked(5) else {
        return;
    };
    // Mostly standard ids in the layout's ranges, sometimes anything at all.
    let raw_id = u32::from_le_bytes([head[0], head[1], head[2], head[3]]);
    let id = if raw_id & 0x8000_0000 != 0 {
        raw_id
    } else {
        raw_id & 0x7ff
    };
    let mut frame = CanFrame::zeroed(id, head[4]);
    let n = body.len().min(frame.data.len());
    frame.data[..n].copy_from_slice(&body[..n]);

    let layout = CanLayout::S1;
    if let Ok(sp) = layout.decode_setpoint(&frame) {
        let mut setpoints = [0.0f32; 31];
        sp.channels.copy_into(&mut setpoints);
        let mut again = None;
        layout
            .pack_setpoints_with(sp.seq, &setpoints, sp.mode, |f| {
                if f.id == frame.id {
                    again = Some(f);
                }
            })
            .expect("decoded setpoints are finite");
        let again = again.expect("the layout sends this id");
        assert_eq!(again.len, frame.len);
        let back = layout.decode_setpoint(&again).expect("own frame decodes");
        assert_eq!(back.channels.raw(), sp.channels.raw());
    }
    if let Ok(fb) = layout.decode_feedback(&frame) {
        let dims = layout
            .node_dims(fb.node)
            .expect("decoded node is in the layout");
        let mut positions = [0.0f32; 31];
        fb.channels.copy_into(&mut positions);
        let mut again = None;
        layout
            .pack_feedback(fb.node, fb.seq, fb.status, &positions[dims], fb.mode, |f| {
                if f.id == frame.id {
                    again = Some(f);
                }
            })
            .expect("decoded feedback repacks");
        let back = layout
            .decode_feedback(&again.expect("the node sends this id"))
            .expect("own frame decodes");
        assert_eq!(back.channels.raw(), fb.channels.raw());
        assert_eq!(back.status, fb.status);
    }
});
