//! The byte layout of every wire type, as data: what the C header and the Python mirror
//! are checked against.

use core::mem::{align_of, offset_of, size_of};

use crate::{
    ActRequest, ActRequestRtc, ActionChunk, ActionChunkRtc, ControlRequest, ControlResponse, Counters, FrameHeader,
    HeadSetInfo, LoadRecord, RtcInfo, StageStamps,
};

/// One field: name, byte offset, size, and its type as the Python mirror writes it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Field {
    pub name: &'static str,
    pub offset: usize,
    pub size: usize,
    /// The ctypes expression of the field's type (`ctypes.c_uint32`, `ctypes.c_float * 32`,
    /// `StageStamps`).
    pub ctype: String,
}

/// How a wire field's type is written in the Python mirror.
pub trait CType {
    fn ctype() -> String;
}

macro_rules! ctype {
    ($($t:ty => $e:expr),* $(,)?) => {
        $(impl CType for $t {
            fn ctype() -> String {
                $e.to_string()
            }
        })*
    };
}

ctype!(u8 => "ctypes.c_uint8", u32 => "ctypes.c_uint32", u64 => "ctypes.c_uint64", f32 => "ctypes.c_float",
    StageStamps => "StageStamps", RtcInfo => "RtcInfo", ActRequest => "ActRequest", ActionChunk => "ActionChunk",
    Counters => "Counters", LoadRecord => "LoadRecord", HeadSetInfo => "HeadSetInfo");

impl<T: CType, const N: usize> CType for [T; N] {
    fn ctype() -> String {
        let t = T::ctype();
        if t.contains(" * ") {
            format!("({t}) * {N}")
        } else {
            format!("{t} * {N}")
        }
    }
}

/// One wire type: its iceoryx2 type name, size, alignment and fields in order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TypeLayout {
    /// The Rust (and C, and Python) struct name.
    pub name: &'static str,
    /// The iceoryx2 type name every peer must use.
    pub type_name: &'static str,
    pub size: usize,
    pub align: usize,
    pub fields: Vec<Field>,
}

fn field_size<T, F>(_: fn(&T) -> &F) -> usize {
    size_of::<F>()
}

fn field_ctype<T, F: CType>(_: fn(&T) -> &F) -> String {
    F::ctype()
}

macro_rules! layout {
    ($t:ident, $tn:literal; $($f:ident),* $(,)?) => {
        TypeLayout {
            name: stringify!($t),
            type_name: $tn,
            size: size_of::<$t>(),
            align: align_of::<$t>(),
            fields: vec![$(Field {
                name: stringify!($f),
                offset: offset_of!($t, $f),
                size: field_size::<$t, _>(|x| &x.$f),
                ctype: field_ctype::<$t, _>(|x| &x.$f),
            }),*],
        }
    };
}

/// Every wire type, in dependency order (a type comes after the types it contains).
pub fn all() -> Vec<TypeLayout> {
    vec![
        layout!(FrameHeader, "lmoe::FrameHeader";
            protocol, format, sequence, capture_ns, publish_ns, width, height, stride, _reserved),
        layout!(ActRequest, "lmoe::ActRequest";
            protocol, frame_selector, request_id, sent_ns, min_frame_sequence, max_frame_age_ns, noise_seed,
            has_noise_seed, proprio_len, instruction_len, camera_len, proprio, instruction, camera, action_period_ns,
            heads_len, _reserved, heads, deadline_ns),
        layout!(StageStamps, "lmoe::StageStamps";
            capture_ns, publish_ns, request_sent_ns, server_received_ns, preprocess_done_ns, vision_done_ns,
            lcvr_done_ns, denoise_done_ns, response_sent_ns),
        layout!(ActionChunk, "lmoe::ActionChunk";
            protocol, status, request_id, frame_sequence, checkpoint_version, checkpoint_hash, stamps, horizon,
            action_dim, n_action_steps, n_steps, n_experts, error_len, experts, timesteps, gate, actions, error,
            n_cameras, backbone_precision, camera_sequences, camera_name_lens, camera_names, action_period_ns, heads_len,
            deadline_missed, heads_precision, _reserved, heads),
        layout!(ActRequestRtc, "lmoe::ActRequestRtc";
            request, prefix_start_ns, delay, execution_horizon, prefix_rows, prefix_dim, prefix),
        layout!(RtcInfo, "lmoe::RtcInfo"; offset, delay, prefix_rows, _reserved),
        layout!(ActionChunkRtc, "lmoe::ActionChunkRtc"; chunk, rtc),
        layout!(ControlRequest, "lmoe::ControlRequest"; protocol, op, request_id, path_len, heads_len, path, heads),
        layout!(LoadRecord, "lmoe::LoadRecord";
            ticket, version, hash, requested_ns, finished_ns, status, source_len, reason_len, heads_len, source,
            reason, heads),
        layout!(Counters, "lmoe::Counters";
            uptime_ns, frames_received, bad_frames, requests, responses_ok, responses_error, swaps_ok,
            swaps_failed, control_requests, dead_nodes_cleaned, heap_live_bytes, requests_abandoned,
            requests_waiting, ipc_errors, budget_waits, dead_nodes_unremovable,
            dead_node_scan_running_ms, deadline_requests, deadline_misses),
        layout!(HeadSetInfo, "lmoe::HeadSetInfo";
            version, hash, requests, deadline_misses, proprio_dim, action_dim, horizon, action_steps, name_len,
            source_len, precision, _reserved, name, source),
        layout!(ControlResponse, "lmoe::ControlResponse";
            protocol, status, request_id, ticket, live_version, live_hash, counters, final_response, message_len,
            live_source_len, n_history, live_proprio_dim, live_action_dim, live_horizon, live_action_steps,
            message, live_source, history, n_head_sets, backbone_precision, head_sets),
    ]
}

/// The layout table as text, one line per type and per field, in the form the C and
/// Python layout printers write: `TYPE name type_name size align` then
/// `FIELD type field offset size`.
pub fn render() -> String {
    let mut s = String::new();
    for t in all() {
        s.push_str(&format!("TYPE {} {} {} {}\n", t.name, t.type_name, t.size, t.align));
        for f in &t.fields {
            s.push_str(&format!("FIELD {} {} {} {}\n", t.name, f.name, f.offset, f.size));
        }
    }
    s
}

/// The layout table as Markdown, the page `docs/wire-layout.md`: each type's iceoryx2 type
/// name, size and alignment, then every field's byte offset and size. A test keeps the
/// committed page equal to this, so a client author never computes an offset by hand.
pub fn markdown() -> String {
    let mut s = format!(
        "# Wire layouts (protocol {})\n\nGenerated from `lmoe_schema::layout::all()` (the Rust `#[repr(C)]` types); a test fails when \
         this page is not what the code generates. Little-endian, as every host iceoryx2 runs on; every byte \
         belongs to a named field (no implicit padding; `_reserved` fields are written as zero and ignored). \
         Array fields give their whole size: `proprio` is 32 `f32`, `gate` is 32 x 16 `f32` row-major, and so on \
         (bounds in `schema/include/lmoe_wire.h`).\n",
        crate::PROTOCOL_VERSION
    );
    for t in all() {
        s.push_str(&format!(
            "\n## `{}`\n\niceoryx2 type name `{}`, size {} bytes, alignment {}.\n\n| field | offset | size |\n|---|---:|---:|\n",
            t.name, t.type_name, t.size, t.align
        ));
        for f in &t.fields {
            s.push_str(&format!("| `{}` | {} | {} |\n", f.name, f.offset, f.size));
        }
    }
    s
}

/// `schema/include/lmoe_limits.h`: the protocol version, every bound and every status code,
/// the constants both C headers (`lmoe_wire.h` and the C ABI's `lmoe.h`) include instead of
/// defining them each.
pub fn c_limits() -> String {
    use crate::*;
    let mut s = format!(
        "/* The lmoe wire's protocol version, bounds and status codes, included by lmoe_wire.h and\n \
         * the C ABI's lmoe.h. Generated from lmoe-schema; do not edit:\n \
         * `LMOE_BLESS=1 cargo test -p lmoe-schema c_limits` rewrites it. */\n\
         #ifndef LMOE_LIMITS_H\n#define LMOE_LIMITS_H\n\n#define LMOE_PROTOCOL_VERSION {PROTOCOL_VERSION}\n"
    );
    let actions = "(LMOE_MAX_HORIZON * LMOE_MAX_ACTION_DIM)";
    for (name, v) in [
        ("PROPRIO", MAX_PROPRIO.to_string()),
        ("INSTRUCTION", MAX_INSTRUCTION.to_string()),
        ("HORIZON", MAX_HORIZON.to_string()),
        ("ACTION_DIM", MAX_ACTION_DIM.to_string()),
        ("ACTIONS", actions.to_string()),
        ("DDIM_STEPS", MAX_DDIM_STEPS.to_string()),
        ("EXPERTS", MAX_EXPERTS.to_string()),
        ("ERROR", MAX_ERROR.to_string()),
        ("PATH", MAX_PATH.to_string()),
        ("RECORD_TEXT", MAX_RECORD_TEXT.to_string()),
        ("HISTORY", MAX_HISTORY.to_string()),
        ("CAMERAS", MAX_CAMERAS.to_string()),
        ("CAMERA_NAME", MAX_CAMERA_NAME.to_string()),
        ("HEADS_NAME", MAX_HEADS_NAME.to_string()),
        ("HEAD_SETS", MAX_HEAD_SETS.to_string()),
        ("FRAME_SIDE", MAX_FRAME_SIDE.to_string()),
    ] {
        s.push_str(&format!("#define LMOE_MAX_{name} {v}\n"));
    }
    s.push_str(
        "\n/* Status codes (ActionChunk.status, ControlResponse.status, LoadRecord.status). Which\n \
         * request gets which is listed in docs/wire.md; the error text says why. */\n",
    );
    for st in Status::ALL {
        s.push_str(&format!("#define LMOE_STATUS_{} {}u\n", st.name().to_uppercase(), st.code()));
    }
    s.push_str("\n#endif\n");
    s
}

/// The lines of `client/python/src/lmoe/wire.py` between these two are [`python`]'s.
pub const PYTHON_BEGIN: &str =
    "# --- generated from lmoe_schema::layout::all(): `LMOE_BLESS=1 cargo test -p lmoe-schema python_mirror` rewrites it ---";
pub const PYTHON_END: &str = "# --- end of the generated layouts ---";

/// The Python mirror's struct classes: one ctypes `Structure` per wire type, in
/// [`all`]'s order, with its iceoryx2 type name; a class takes the extra methods that
/// `_METHODS` in `wire.py` gives it by name.
pub fn python() -> String {
    let mut s = String::new();
    for t in all() {
        s.push_str(&format!(
            "\n\nclass {n}(ctypes.Structure, *_METHODS.get(\"{n}\", ())):\n    _fields_ = [\n",
            n = t.name
        ));
        for f in &t.fields {
            s.push_str(&format!("        (\"{}\", {}),\n", f.name, f.ctype));
        }
        s.push_str(&format!(
            "    ]\n\n    @staticmethod\n    def type_name() -> str:\n        return \"{}\"\n",
            t.type_name
        ));
    }
    let names: Vec<&str> = all().iter().map(|t| t.name).collect();
    s.push_str(&format!("\n\nALL = [{}]\n", names.join(", ")));
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The struct classes of `client/python/src/lmoe/wire.py` are what [`python`]
    /// generates; `LMOE_BLESS=1` rewrites them.
    #[test]
    fn the_python_mirror_is_the_generated_one() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../client/python/src/lmoe/wire.py");
        let text = std::fs::read_to_string(&path).unwrap();
        let (Some(b), Some(e)) = (text.find(PYTHON_BEGIN), text.find(PYTHON_END)) else {
            panic!("wire.py has no generated region (the lines {PYTHON_BEGIN:?} and {PYTHON_END:?})");
        };
        let start = b + PYTHON_BEGIN.len();
        let want = python() + "\n";
        if std::env::var_os("LMOE_BLESS").is_some() {
            let new = format!("{}{}{}", &text[..start], want, &text[e..]);
            std::fs::write(&path, new).unwrap();
            return;
        }
        assert!(
            text[start..e] == want,
            "wire.py's layouts are stale: run `LMOE_BLESS=1 cargo test -p lmoe-schema python_mirror`"
        );
    }

    /// The committed file `rel` (from this crate) is `want`; with `LMOE_BLESS=1` it is
    /// rewritten first. `test` names the test that blesses it.
    fn generated(rel: &str, want: &str, test: &str) {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(rel);
        if std::env::var_os("LMOE_BLESS").is_some() {
            std::fs::write(&path, want).unwrap();
        }
        let got = std::fs::read_to_string(&path).unwrap_or_default();
        assert!(got == want, "{rel} is stale: run `LMOE_BLESS=1 cargo test -p lmoe-schema {test}`");
    }

    /// `schema/include/lmoe_limits.h` is what [`c_limits`] generates.
    #[test]
    fn the_c_limits_header_is_the_generated_one() {
        generated("include/lmoe_limits.h", &c_limits(), "c_limits");
    }

    /// `include/lmoe_wire_types.h`, the C structs of every wire type, is what cbindgen makes of
    /// this crate's `#[repr(C)]` definitions (fields, docs and array bounds by name).
    #[test]
    fn the_c_wire_structs_are_the_generated_ones() {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
        let bounds = [
            "MAX_PROPRIO",
            "MAX_INSTRUCTION",
            "MAX_HORIZON",
            "MAX_ACTION_DIM",
            "MAX_ACTIONS",
            "MAX_DDIM_STEPS",
            "MAX_EXPERTS",
            "MAX_ERROR",
            "MAX_PATH",
            "MAX_RECORD_TEXT",
            "MAX_HISTORY",
            "MAX_CAMERAS",
            "MAX_CAMERA_NAME",
            "MAX_HEADS_NAME",
            "MAX_HEAD_SETS",
        ];
        let config = cbindgen::Config {
            language: cbindgen::Language::C,
            header: Some(
                "/* The C structs of the lmoe wire, included by lmoe_wire.h (which says how they are used).\n \
                 * Generated by cbindgen from schema/src; do not edit:\n \
                 * `LMOE_BLESS=1 cargo test -p lmoe-schema c_wire_structs` rewrites it. */"
                    .into(),
            ),
            include_guard: Some("LMOE_WIRE_TYPES_H".into()),
            documentation: true,
            sys_includes: vec!["stdint.h".into()],
            includes: vec!["lmoe_limits.h".into()],
            no_includes: true,
            export: cbindgen::ExportConfig {
                // Every wire type, and nothing else: constants are lmoe_limits.h's.
                include: all().iter().map(|t| t.name.to_string()).collect(),
                item_types: vec![cbindgen::ItemType::Structs],
                rename: bounds.iter().map(|b| (b.to_string(), format!("LMOE_{b}"))).collect(),
                ..Default::default()
            },
            ..Default::default()
        };
        let mut out = Vec::new();
        let mut builder = cbindgen::Builder::new().with_config(config);
        for f in ["lib.rs", "frame.rs", "act.rs", "control.rs"] {
            builder = builder.with_src(root.join("src").join(f));
        }
        builder.generate().expect("cbindgen parses the schema").write(&mut out);
        generated("include/lmoe_wire_types.h", &String::from_utf8(out).unwrap(), "c_wire_structs");
    }

    /// Each type's iceoryx2 type name is `lmoe::` and its struct name, as lmoe_wire.h states.
    #[test]
    fn every_type_name_is_the_struct_name_in_the_lmoe_namespace() {
        for t in all() {
            assert_eq!(t.type_name, format!("lmoe::{}", t.name));
        }
    }

    /// `docs/wire-layout.md` is what [`markdown`] generates.
    #[test]
    fn the_published_layout_page_is_the_generated_one() {
        generated("../docs/wire-layout.md", &markdown(), "layout_page");
    }

    /// Sizes and alignments pinned: a change here is a protocol change.
    #[test]
    fn sizes_and_alignments_are_pinned() {
        let got: Vec<_> = all().iter().map(|t| (t.name, t.size, t.align)).collect();
        assert_eq!(
            got,
            vec![
                ("FrameHeader", 48, 8),
                ("ActRequest", 792, 8),
                ("StageStamps", 72, 8),
                ("ActionChunk", 7032, 8),
                ("ActRequestRtc", 4912, 8),
                ("RtcInfo", 16, 4),
                ("ActionChunkRtc", 7048, 8),
                ("ControlRequest", 1080, 8),
                ("LoadRecord", 472, 8),
                ("Counters", 152, 8),
                ("HeadSetInfo", 288, 8),
                ("ControlResponse", 10536, 8),
            ]
        );
    }

    /// Fields are in declaration order, do not overlap and leave no implicit padding
    /// (every byte is a named field), so C and Python cannot disagree about gaps.
    #[test]
    fn fields_are_packed_in_order_without_implicit_padding() {
        for t in all() {
            let mut end = 0;
            for f in &t.fields {
                assert_eq!(f.offset, end, "{}.{} starts at {} after a field ending at {end}", t.name, f.name, f.offset);
                end = f.offset + f.size;
            }
            assert_eq!(end, t.size, "{} has {} bytes of tail padding", t.name, t.size - end);
        }
    }

    /// A message crosses a byte link as its bytes and comes back equal; any other length
    /// is refused.
    #[test]
    fn pod_bytes_round_trip_and_wrong_lengths_are_refused() {
        use crate::{ActRequest, ActionChunk, Pod};
        let mut r = ActRequest::zeroed();
        r.request_id = 0x0123_4567_89ab_cdef;
        r.set_instruction("stack the cubes").unwrap();
        let b = r.as_bytes().to_vec();
        assert_eq!(b.len(), 792);
        let back = ActRequest::from_bytes(&b).unwrap();
        assert_eq!(back.as_bytes(), r.as_bytes());
        assert_eq!(back.request_id, r.request_id);
        assert!(ActRequest::from_bytes(&b[1..]).is_none());
        assert!(ActionChunk::from_bytes(&b).is_none());
        // Unaligned input is fine.
        let mut shifted = vec![0u8];
        shifted.extend_from_slice(&b);
        assert_eq!(ActRequest::from_bytes(&shifted[1..]).unwrap().request_id, r.request_id);
    }

    #[test]
    fn some_offsets_are_pinned() {
        let off = |t: &str, f: &str| {
            all().into_iter().find(|x| x.name == t).unwrap().fields.into_iter().find(|x| x.name == f).unwrap().offset
        };
        assert_eq!(off("FrameHeader", "sequence"), 8);
        assert_eq!(off("FrameHeader", "stride"), 40);
        assert_eq!(off("ActRequest", "proprio"), 64);
        assert_eq!(off("ActRequest", "instruction"), 192);
        assert_eq!(off("ActionChunk", "stamps"), 40);
        assert_eq!(off("ActionChunk", "actions"), 2440);
        assert_eq!(off("ControlResponse", "history"), 672);
        assert_eq!(off("ActRequest", "heads"), 752);
        assert_eq!(off("ActRequest", "deadline_ns"), 784);
        assert_eq!(off("ActionChunk", "heads"), 7000);
        assert_eq!(off("ActionChunk", "heads_precision"), 6992);
        assert_eq!(off("ControlRequest", "heads"), 1048);
        assert_eq!(off("ActRequest", "camera"), 704);
        assert_eq!(off("ActionChunk", "camera_sequences"), 6800);
        assert_eq!(off("ActRequest", "action_period_ns"), 736);
        assert_eq!(off("ActionChunk", "action_period_ns"), 6976);
        assert_eq!(off("ActRequestRtc", "prefix_start_ns"), 792);
        assert_eq!(off("ActRequestRtc", "prefix"), 816);
        assert_eq!(off("ActionChunkRtc", "rtc"), 7032);
    }

    #[test]
    fn type_names_are_explicit_and_unique() {
        let names: std::collections::BTreeSet<_> = all().iter().map(|t| t.type_name).collect();
        assert_eq!(names.len(), all().len());
        assert!(names.iter().all(|n| n.starts_with("lmoe::")));
    }
}
