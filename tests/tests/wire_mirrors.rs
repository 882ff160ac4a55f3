//! The C header and the Python ctypes mirror have exactly the Rust wire layout: every
//! type's size, alignment and iceoryx2 type name, every field's offset and size.

use std::process::Command;

use lmoe_tests::{python_with, repo_root, PythonNeed, TempDir};

#[test]
fn python_ctypes_mirror_matches_the_rust_layout() {
    let Some(py) = python_with(&PythonNeed::of(&[])) else { return };
    let out = Command::new(py).arg(repo_root().join("client/python/src/lmoe/wire.py")).output().expect("run python");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert_eq!(String::from_utf8(out.stdout).unwrap(), lmoe_schema::layout::render());
}

#[test]
fn c_header_matches_the_rust_layout() {
    let tmp = TempDir::new("c-layout");
    // A C program that prints the table in the same format, generated from the Rust
    // table's field names (the offsets and sizes come from the C compiler).
    let mut c = String::from("#include <stdio.h>\n#include <stddef.h>\n#include \"lmoe_wire.h\"\n");
    c.push_str("#define SZ(t, f) sizeof(((t *)0)->f)\nint main(void) {\n");
    for t in lmoe_schema::layout::all() {
        c.push_str(&format!(
            "  printf(\"TYPE {n} {tn} %zu %zu\\n\", sizeof({n}), _Alignof({n}));\n",
            n = t.name,
            tn = t.type_name
        ));
        for f in &t.fields {
            c.push_str(&format!(
                "  printf(\"FIELD {n} {f} %zu %zu\\n\", offsetof({n}, {f}), SZ({n}, {f}));\n",
                n = t.name,
                f = f.name
            ));
        }
    }
    c.push_str("  return 0;\n}\n");
    let src = tmp.path().join("layout.c");
    std::fs::write(&src, c).unwrap();
    let exe = tmp.path().join("layout");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let st = Command::new(&cc)
        .args(["-std=c11", "-Wall", "-Werror", "-I"])
        .arg(repo_root().join("schema/include"))
        .arg(&src)
        .arg("-o")
        .arg(&exe)
        .status()
        .expect("a C compiler (cc) is needed for this test");
    assert!(st.success(), "the C header does not compile with the Rust field names");
    let out = Command::new(&exe).output().unwrap();
    assert_eq!(String::from_utf8(out.stdout).unwrap(), lmoe_schema::layout::render());
}

/// A C file may include both headers (the wire's and the C ABI's): the constants they share
/// are defined once, in lmoe_limits.h, so nothing is defined twice with other text.
#[test]
fn the_wire_header_and_the_c_abi_header_compile_together() {
    let tmp = TempDir::new("c-both");
    let src = tmp.path().join("both.c");
    let text = "#include \"lmoe.h\"\n#include \"lmoe_wire.h\"\n\
                int main(void) { return LMOE_MAX_ACTIONS == 1024 && LMOE_STATUS_OK == 0 ? 0 : 1; }\n";
    std::fs::write(&src, text).unwrap();
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let out = Command::new(&cc)
        .args(["-std=c11", "-Wall", "-Wextra", "-Werror", "-c", "-o"])
        .arg(tmp.path().join("both.o"))
        .arg("-I")
        .arg(repo_root().join("client/ffi/include"))
        .arg("-I")
        .arg(repo_root().join("schema/include"))
        .arg(&src)
        .output()
        .expect("a C compiler (cc) is needed for this test");
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn c_header_and_python_constants_match_rust() {
    // The header and the limits it includes.
    let h = ["lmoe_wire.h", "lmoe_limits.h"]
        .map(|f| std::fs::read_to_string(repo_root().join("schema/include").join(f)).unwrap())
        .concat();
    let py = std::fs::read_to_string(repo_root().join("client/python/src/lmoe/wire.py")).unwrap();
    use lmoe_schema::*;
    for (name, v) in [
        ("PROTOCOL_VERSION", PROTOCOL_VERSION as usize),
        ("MAX_PROPRIO", MAX_PROPRIO),
        ("MAX_INSTRUCTION", MAX_INSTRUCTION),
        ("MAX_HORIZON", MAX_HORIZON),
        ("MAX_ACTION_DIM", MAX_ACTION_DIM),
        ("MAX_DDIM_STEPS", MAX_DDIM_STEPS),
        ("MAX_EXPERTS", MAX_EXPERTS),
        ("MAX_ERROR", MAX_ERROR),
        ("MAX_PATH", MAX_PATH),
        ("MAX_RECORD_TEXT", MAX_RECORD_TEXT),
        ("MAX_HISTORY", MAX_HISTORY),
        ("MAX_CAMERAS", MAX_CAMERAS),
        ("MAX_CAMERA_NAME", MAX_CAMERA_NAME),
        ("MAX_HEADS_NAME", MAX_HEADS_NAME),
        ("MAX_HEAD_SETS", MAX_HEAD_SETS),
        ("MAX_FRAME_SIDE", MAX_FRAME_SIDE as usize),
    ] {
        let c_line = format!("#define LMOE_{name} {v}");
        assert!(h.contains(&c_line), "C header lacks '{c_line}'");
        let py_line = format!("{name} = {v}\n");
        assert!(py.contains(&py_line), "Python mirror lacks '{py_line}'");
    }
    for (name, v) in [
        ("FRAME_LATEST", FRAME_LATEST),
        ("FRAME_AT_LEAST", FRAME_AT_LEAST),
        ("PRECISION_F32", PRECISION_F32),
        ("PRECISION_BF16", PRECISION_BF16),
        ("PRECISION_INT8", PRECISION_INT8),
    ] {
        let c_line = format!("#define LMOE_{name} {v}u\n");
        assert!(h.contains(&c_line), "C header lacks '{c_line}'");
        let py_line = format!("{name} = {v}\n");
        assert!(py.contains(&py_line), "Python mirror lacks '{py_line}'");
    }
    assert_eq!(PROPRIO_ABS_MAX, 1e6, "update the C and Python spellings below");
    assert!(h.contains("#define LMOE_PROPRIO_ABS_MAX 1.0e6f"), "C header lacks LMOE_PROPRIO_ABS_MAX");
    assert!(py.contains("PROPRIO_ABS_MAX = 1e6\n"), "Python mirror lacks PROPRIO_ABS_MAX");
    // The service contract a third party must match (lmoe_schema::services).
    use lmoe_schema::services as svc;
    let mut contract = service_settings();
    contract.extend([
        ("WAKE_FRAME", svc::WAKE_FRAME),
        ("WAKE_ACT", svc::WAKE_ACT),
        ("WAKE_CONTROL", svc::WAKE_CONTROL),
        ("FUTURE_TOLERANCE_NS", FUTURE_TOLERANCE_NS as usize),
    ]);
    for (name, v) in contract {
        let c_line = format!("#define LMOE_{name} {v}u");
        assert!(h.contains(&c_line), "C header lacks '{c_line}'");
        let py_v = if v >= 1_000_000 {
            format!("{}_{:03}_{:03}", v / 1_000_000, v / 1000 % 1000, v % 1000)
        } else {
            v.to_string()
        };
        let py_line = format!("{name} = {py_v}\n");
        assert!(py.contains(&py_line), "Python mirror lacks '{py_line}'");
    }
    for s in Status::ALL {
        let c_line = format!("#define LMOE_STATUS_{} {}u", s.name().to_uppercase(), s.code());
        assert!(h.contains(&c_line), "C header lacks '{c_line}'");
        assert!(py.contains(&format!("{}: \"{}\"", s.code(), s.name())), "Python mirror lacks status {}", s.name());
    }
}

/// docs/wire.md, the page a third party writes a client from, states every service setting
/// with the value the server uses, every event id, the protocol version, every service and
/// every status with its code.
#[test]
fn the_wire_page_states_every_setting_event_service_and_status() {
    let page = std::fs::read_to_string(repo_root().join("docs/wire.md")).unwrap();
    use lmoe_schema::services as svc;
    for (name, v) in service_settings() {
        let row = format!("| `{name}` | {v} |");
        assert!(page.contains(&row), "docs/wire.md lacks the row '{row}'");
    }
    for (name, v) in [("WAKE_FRAME", svc::WAKE_FRAME), ("WAKE_ACT", svc::WAKE_ACT), ("WAKE_CONTROL", svc::WAKE_CONTROL)]
    {
        let text = format!("`{name}` ({v})");
        assert!(page.contains(&text), "docs/wire.md lacks '{text}'");
    }
    let proto = format!("`PROTOCOL_VERSION` ({})", lmoe_schema::PROTOCOL_VERSION);
    assert!(page.contains(&proto), "docs/wire.md lacks '{proto}'");
    for svc_name in ["NS/frames", "NS/act", "NS/act_rtc", "NS/control", "NS/server_wake", "NS/client_wake"] {
        assert!(page.contains(&format!("`{svc_name}`")), "docs/wire.md lacks {svc_name}");
    }
    for s in lmoe_schema::Status::ALL {
        let row = format!("| `{}` | {} |", s.name(), s.code());
        assert!(page.contains(&row), "docs/wire.md's status table lacks '{row}'");
    }
}

/// Every setting the server creates its services with, by its constant's name.
fn service_settings() -> Vec<(&'static str, usize)> {
    use lmoe_schema::services as svc;
    vec![
        ("FRAME_SUBSCRIBER_BUFFER", svc::FRAME_SUBSCRIBER_BUFFER),
        ("FRAME_SUBSCRIBER_BORROWED", svc::FRAME_SUBSCRIBER_BORROWED),
        ("FRAME_MAX_SUBSCRIBERS", svc::FRAME_MAX_SUBSCRIBERS),
        ("FRAME_MAX_PUBLISHERS", svc::FRAME_MAX_PUBLISHERS),
        ("FRAME_HISTORY", svc::FRAME_HISTORY),
        ("ACT_MAX_CLIENTS", svc::ACT_MAX_CLIENTS),
        ("MAX_SERVERS", svc::MAX_SERVERS),
        ("ACT_MAX_ACTIVE_PER_CLIENT", svc::ACT_MAX_ACTIVE_PER_CLIENT),
        ("CONTROL_MAX_CLIENTS", svc::CONTROL_MAX_CLIENTS),
        ("CONTROL_MAX_ACTIVE_PER_CLIENT", svc::CONTROL_MAX_ACTIVE_PER_CLIENT),
        ("CONTROL_RESPONSE_BUFFER", svc::CONTROL_RESPONSE_BUFFER),
        ("MAX_NODES", svc::MAX_NODES),
        ("WAKE_MAX_EVENT_ID", svc::WAKE_MAX_EVENT_ID),
    ]
}
