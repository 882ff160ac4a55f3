//! Tokenizer, instruction limits, and refusal of every checkpoint and backbone defect.

use std::collections::HashMap;

use candle_core::Device;
use lmoe_model::backbone::{ClipTokenizer, CLIP_TOKENIZER_JSON};
use lmoe_model::config::PolicyConfig;
use lmoe_model::{Backbone, ModelError, Policy};
use lmoe_tests::{backbone_dir, fixture, write_f32, Golden, TempDir};

fn tokenizer() -> ClipTokenizer {
    ClipTokenizer::from_bytes(CLIP_TOKENIZER_JSON, 77).expect("embedded tokenizer loads")
}

#[test]
fn tokenizer_ids_equal_the_references() {
    let text = std::fs::read_to_string(fixture("tokenizer_ids.json")).unwrap();
    let cases: Vec<serde_json::Value> = serde_json::from_str(&text).unwrap();
    assert!(cases.len() >= 5);
    let tok = tokenizer();
    for c in &cases {
        let s = c["text"].as_str().unwrap();
        let want: Vec<u32> = c["ids"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect();
        assert_eq!(tok.encode(s).unwrap(), want, "{s:?}");
    }
    // Capitals, punctuation, digits and non-ASCII are all among them.
    let all: String = cases.iter().map(|c| c["text"].as_str().unwrap()).collect();
    assert!(all.chars().any(|c| c.is_uppercase()) && all.contains('!') && all.contains('2') && !all.is_ascii());
}

#[test]
fn empty_and_overlong_instructions_are_refused() {
    let tok = tokenizer();
    for bad in ["", "   ", "\n\t"] {
        assert!(matches!(tok.encode(bad), Err(ModelError::Instruction(_))), "{bad:?}");
    }
    // 75 words of one token each, plus start and end: exactly 77 is accepted, 78 refused.
    let ok = vec!["cup"; 75].join(" ");
    assert_eq!(tok.encode(&ok).unwrap().len(), 77);
    let long = vec!["cup"; 76].join(" ");
    match tok.encode(&long) {
        Err(ModelError::Instruction(m)) => assert!(m.contains("78 tokens") && m.contains("77"), "{m}"),
        other => panic!("overlong instruction accepted: {other:?}"),
    }
}

/// Named tensors with shapes, in file order.
type Tensors = Vec<(String, Vec<usize>, Vec<f32>)>;

/// The tiny fixture checkpoint's tensors, in file order, and its metadata.
fn tiny_checkpoint() -> (Tensors, HashMap<String, String>) {
    let g = Golden::load(&fixture("tiny").join("policy.safetensors"));
    let spec = lmoe_model::policy::policy_spec(&PolicyConfig::tiny()).expect("the tiny spec");
    let t = spec.iter().map(|(s, _)| (s.name.clone(), g.shape(&s.name).to_vec(), g.get(&s.name).to_vec())).collect();
    (t, g.metadata)
}

fn refused(tmp: &TempDir, tag: &str, t: &[(String, Vec<usize>, Vec<f32>)], meta: HashMap<String, String>) -> String {
    let path = tmp.path().join(format!("{tag}.safetensors"));
    let refs: Vec<(&str, Vec<usize>, Vec<f32>)> =
        t.iter().map(|(n, s, d)| (n.as_str(), s.clone(), d.clone())).collect();
    write_f32(&path, &refs, meta);
    load_err(&path)
}

fn load_err(path: &std::path::Path) -> String {
    let block = PolicyConfig::tiny().backbone;
    match Policy::load(path, &block, 77, &Device::Cpu) {
        Ok(_) => panic!("{} was accepted", path.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn each_checkpoint_defect_is_refused_naming_it() {
    let tmp = TempDir::new("ckpt-defects");
    let (good, meta) = tiny_checkpoint();
    // The unmodified file loads.
    let ok = tmp.path().join("ok.safetensors");
    let refs: Vec<(&str, Vec<usize>, Vec<f32>)> =
        good.iter().map(|(n, s, d)| (n.as_str(), s.clone(), d.clone())).collect();
    write_f32(&ok, &refs, meta.clone());
    Policy::load(&ok, &PolicyConfig::tiny().backbone, 77, &Device::Cpu).expect("good checkpoint loads");

    let without = |name: &str| good.iter().filter(|t| t.0 != name).cloned().collect::<Vec<_>>();
    let replace = |name: &str, shape: Vec<usize>, data: Vec<f32>| {
        good.iter()
            .map(|t| if t.0 == name { (t.0.clone(), shape.clone(), data.clone()) } else { t.clone() })
            .collect::<Vec<_>>()
    };
    let e = refused(&tmp, "missing", &without("moe.gate.weight"), meta.clone());
    assert!(e.contains("'moe.gate.weight'") && e.contains("missing"), "{e}");
    let mut extra = good.clone();
    extra.push(("moe.extra".into(), vec![1], vec![0.0]));
    let e = refused(&tmp, "extra", &extra, meta.clone());
    assert!(e.contains("'moe.extra'") && e.contains("not part of the model"), "{e}");
    let e = refused(&tmp, "shape", &replace("lcvr.view_embed", vec![9, 32], vec![0.0; 9 * 32]), meta.clone());
    assert!(e.contains("'lcvr.view_embed'") && e.contains("shape"), "{e}");
    let e = refused(&tmp, "nan", &replace("denoiser.ln_f.bias", vec![32], vec![f32::NAN; 32]), meta.clone());
    assert!(e.contains("'denoiser.ln_f.bias'") && e.contains("non-finite"), "{e}");
    let e = refused(&tmp, "inf", &replace("lcvr.summary_token", vec![32], vec![f32::INFINITY; 32]), meta.clone());
    assert!(e.contains("'lcvr.summary_token'") && e.contains("non-finite"), "{e}");
    let e = refused(&tmp, "minmax", &replace("normalizer.action_max", vec![7], vec![-9.0; 7]), meta.clone());
    assert!(e.contains("'normalizer.action_min'") && e.contains("min"), "{e}");

    let mut bad_cfg: serde_json::Value = serde_json::from_str(&meta["lmoe.config"]).unwrap();
    bad_cfg["lcvr"]["kv_heads"] = 3.into();
    let m = HashMap::from([("lmoe.format".into(), "1".into()), ("lmoe.config".into(), bad_cfg.to_string())]);
    let e = refused(&tmp, "cfg", &good, m);
    assert!(e.contains("'lcvr.kv_heads'"), "{e}");
    let mut other_bb: serde_json::Value = serde_json::from_str(&meta["lmoe.config"]).unwrap();
    other_bb["backbone"]["text_hidden"] = 512.into();
    let m = HashMap::from([("lmoe.format".into(), "1".into()), ("lmoe.config".into(), other_bb.to_string())]);
    let e = refused(&tmp, "bb", &good, m);
    assert!(e.contains("'backbone.text_hidden'") && e.contains("resident backbone"), "{e}");
    let m = HashMap::from([("lmoe.format".into(), "2".into()), ("lmoe.config".into(), meta["lmoe.config"].clone())]);
    let e = refused(&tmp, "fmt", &good, m);
    assert!(e.contains("'lmoe.format'"), "{e}");
    let m = HashMap::from([("lmoe.format".into(), "1".into())]);
    let e = refused(&tmp, "nocfg", &good, m);
    assert!(e.contains("'lmoe.config'") && e.contains("missing"), "{e}");
    let m = HashMap::from([("lmoe.format".into(), "1".into()), ("lmoe.config".into(), "{not json".into())]);
    let e = refused(&tmp, "badjson", &good, m);
    assert!(e.contains("'lmoe.config'") && e.contains("not JSON"), "{e}");

    // Broken files: truncated, garbage, empty, missing.
    let bytes = std::fs::read(&ok).unwrap();
    let trunc = tmp.path().join("trunc.safetensors");
    std::fs::write(&trunc, &bytes[..bytes.len() / 2]).unwrap();
    assert!(load_err(&trunc).contains("not a valid safetensors file"));
    let garbage = tmp.path().join("garbage.safetensors");
    std::fs::write(&garbage, b"this is not a checkpoint at all, just some bytes").unwrap();
    assert!(load_err(&garbage).contains("not a valid safetensors file"));
    let empty = tmp.path().join("empty.safetensors");
    std::fs::write(&empty, b"").unwrap();
    assert!(load_err(&empty).contains("not a valid safetensors file"));
    assert!(load_err(&tmp.path().join("nope.safetensors")).contains("No such file"));
}

#[test]
fn backbone_defects_are_refused_naming_the_tensor() {
    let tmp = TempDir::new("bb-defects");
    let dir = backbone_dir("tiny", tmp.path());
    let st = dir.join("model.safetensors");
    let g = Golden::load(&st);
    let names: Vec<String> = {
        let mut n: Vec<String> = g.tensors.keys().filter(|n| !n.ends_with("position_ids")).cloned().collect();
        n.sort();
        n
    };
    let write = |drop: &str, add: Option<(&str, Vec<usize>, Vec<f32>)>, reshape: Option<&str>| {
        let mut t: Vec<(&str, Vec<usize>, Vec<f32>)> = names
            .iter()
            .filter(|n| n.as_str() != drop)
            .map(|n| {
                if Some(n.as_str()) == reshape {
                    (n.as_str(), vec![3], vec![0.0; 3])
                } else {
                    (n.as_str(), g.shape(n).to_vec(), g.get(n).to_vec())
                }
            })
            .collect();
        if let Some(a) = add {
            t.push(a);
        }
        write_f32(&st, &t, HashMap::new());
        Backbone::load(dir.to_str().unwrap(), &Device::Cpu).err().map(|e| e.to_string())
    };
    assert_eq!(write("", None, None), None, "the intact backbone loads");
    let e = write("vision_model.embeddings.class_embedding", None, None).expect("missing class_embedding refused");
    assert!(e.contains("'vision_model.embeddings.class_embedding'") && e.contains("missing"), "{e}");
    let e = write("", None, Some("text_model.final_layer_norm.bias")).expect("mis-shaped refused");
    assert!(e.contains("'text_model.final_layer_norm.bias'") && e.contains("shape"), "{e}");
    let e = write("", Some(("vision_model.extra_head.weight", vec![2], vec![0.0; 2])), None).expect("extra refused");
    assert!(e.contains("'vision_model.extra_head.weight'") && e.contains("not part of the model"), "{e}");
    let e = write("logit_scale", None, None).expect("missing logit_scale refused");
    assert!(e.contains("'logit_scale'"), "{e}");
    std::fs::remove_file(dir.join("tokenizer.json")).unwrap();
    write("", None, None);
    let e = Backbone::load(dir.to_str().unwrap(), &Device::Cpu).expect_err("no tokenizer refused").to_string();
    assert!(e.contains("tokenizer.json"), "{e}");
}
