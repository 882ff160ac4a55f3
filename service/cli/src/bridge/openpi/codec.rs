//! openpi's messages: msgpack maps whose numpy arrays are maps of `__ndarray__`, `data`,
//! `dtype` and `shape` (openpi-client's `msgpack_numpy`), read into an lmoe request and
//! written back as openpi's response. Nothing transport-specific: bytes in, bytes out.

use std::fmt;

use rmpv::{Value, ValueRef};

/// Where in an observation each input sits; a key is looked up as written first, then as a
/// `/`-separated path through nested maps (`images/cam_high` finds ALOHA's image).
#[derive(Debug, Clone)]
pub struct Keys {
    pub image: String,
    pub state: String,
    pub prompt: String,
    pub seed: String,
}

/// What a robot sent, checked: ready to become a frame and an act request.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// Packed RGB rows, `3 * width` bytes each.
    pub rgb: Vec<u8>,
    pub width: u32,
    pub height: u32,
    pub state: Vec<f32>,
    pub prompt: String,
    pub noise_seed: Option<u64>,
}

/// Why an observation was refused; its text goes back to the client as openpi's error frame.
#[derive(Debug, Clone, PartialEq)]
pub struct BadObservation(pub String);

impl fmt::Display for BadObservation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for BadObservation {}

fn bad<T>(msg: impl Into<String>) -> Result<T, BadObservation> {
    Err(BadObservation(msg.into()))
}

/// Nesting an observation may have (openpi's are two deep); deeper is refused before it
/// could exhaust the stack.
const MAX_DEPTH: usize = 16;

/// Limits the gateway holds observations to.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Largest image payload (`H * W * 3`).
    pub max_image_bytes: usize,
    /// Most proprio values (the wire's bound).
    pub max_state: usize,
    /// Longest prompt in bytes (the wire's bound).
    pub max_prompt: usize,
}

/// A numpy array as openpi packs it, borrowed from the message.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray<'a> {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: &'a [u8],
}

/// The element types an observation may carry (little-endian, as numpy writes on x86 and
/// ARM; big-endian arrays are refused by name).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    U8,
    I32,
    I64,
    F16,
    F32,
    F64,
}

impl Dtype {
    fn parse(s: &str) -> Result<Self, BadObservation> {
        // numpy's `dtype.str`: byte order (`<` little, `>` big, `|` not applicable) + kind + size.
        let (order, code) = s.split_at(s.len().min(1));
        if order == ">" {
            return bad(format!("dtype '{s}' is big-endian: send little-endian arrays"));
        }
        if order != "<" && order != "|" && order != "=" {
            return bad(format!("dtype '{s}' is not a numpy dtype string"));
        }
        Ok(match code {
            "u1" => Self::U8,
            "i4" => Self::I32,
            "i8" => Self::I64,
            "f2" => Self::F16,
            "f4" => Self::F32,
            "f8" => Self::F64,
            _ => return bad(format!("dtype '{s}' is not one of uint8, int32, int64, float16, float32, float64")),
        })
    }

    fn size(self) -> usize {
        match self {
            Self::U8 => 1,
            Self::F16 => 2,
            Self::I32 | Self::F32 => 4,
            Self::I64 | Self::F64 => 8,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Self::U8 => "uint8",
            Self::I32 => "int32",
            Self::I64 => "int64",
            Self::F16 => "float16",
            Self::F32 => "float32",
            Self::F64 => "float64",
        }
    }
}

impl<'a> NdArray<'a> {
    /// The array an openpi map holds, `None` when the value is not one.
    fn from_value(v: &ValueRef<'a>, what: &str) -> Result<Option<Self>, BadObservation> {
        let ValueRef::Map(m) = v else { return Ok(None) };
        if get(m, "__ndarray__").is_none() {
            return Ok(None);
        }
        let Some(ValueRef::Binary(data)) = get(m, "data") else {
            return bad(format!("{what}: a numpy array without its 'data' bytes"));
        };
        let dtype = match get(m, "dtype") {
            Some(ValueRef::String(s)) => Dtype::parse(s.as_str().unwrap_or(""))?,
            Some(ValueRef::Binary(b)) => Dtype::parse(std::str::from_utf8(b).unwrap_or(""))?,
            _ => return bad(format!("{what}: a numpy array without its 'dtype'")),
        };
        let Some(ValueRef::Array(dims)) = get(m, "shape") else {
            return bad(format!("{what}: a numpy array without its 'shape'"));
        };
        let mut shape = Vec::with_capacity(dims.len());
        for d in dims {
            match d.as_u64().and_then(|d| usize::try_from(d).ok()) {
                Some(d) => shape.push(d),
                None => return bad(format!("{what}: shape {dims:?} is not a list of sizes")),
            }
        }
        let want = shape.iter().try_fold(dtype.size(), |n, &d| n.checked_mul(d));
        if want != Some(data.len()) {
            return bad(format!(
                "{what}: shape {shape:?} of {} needs {} bytes, the array has {}",
                dtype.name(),
                want.map_or("too many".to_string(), |w| w.to_string()),
                data.len()
            ));
        }
        Ok(Some(Self { dtype, shape, data }))
    }

    /// The elements as f32 (half and double precision converted, integers cast).
    fn to_f32(&self) -> Vec<f32> {
        let d = self.data;
        match self.dtype {
            Dtype::U8 => d.iter().map(|&b| b as f32).collect(),
            Dtype::I32 => d.chunks_exact(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32).collect(),
            Dtype::I64 => {
                d.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32).collect()
            }
            Dtype::F16 => d.chunks_exact(2).map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]]))).collect(),
            Dtype::F32 => d.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
            Dtype::F64 => {
                d.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32).collect()
            }
        }
    }
}

/// IEEE half to single precision (subnormals, infinities and NaN included).
fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let frac = (h & 0x3ff) as u32;
    let bits = match (exp, frac) {
        (0, 0) => sign,
        (0, f) => {
            // Subnormal: value f * 2^-24.
            let v = f as f32 * (1.0 / 16_777_216.0);
            return if sign != 0 { -v } else { v };
        }
        (0x1f, f) => sign | 0x7f80_0000 | (f << 13),
        (e, f) => sign | ((e + 112) << 23) | (f << 13),
    };
    f32::from_bits(bits)
}

/// The value under `key` in a map whose keys are strings or bytes (numpy's maps use bytes).
fn get<'v, 'a>(m: &'v [(ValueRef<'a>, ValueRef<'a>)], key: &str) -> Option<&'v ValueRef<'a>> {
    m.iter()
        .find(|(k, _)| match k {
            ValueRef::String(s) => s.as_bytes() == key.as_bytes(),
            ValueRef::Binary(b) => *b == key.as_bytes(),
            _ => false,
        })
        .map(|(_, v)| v)
}

/// `key` in `m` as written, else as a path whose first part names a nested map.
fn lookup<'v, 'a>(m: &'v [(ValueRef<'a>, ValueRef<'a>)], key: &str) -> Option<&'v ValueRef<'a>> {
    if let Some(v) = get(m, key) {
        return Some(v);
    }
    key.match_indices('/').find_map(|(i, _)| match get(m, &key[..i]) {
        Some(ValueRef::Map(inner)) => lookup(inner, &key[i + 1..]),
        _ => None,
    })
}

fn keys_of(m: &[(ValueRef<'_>, ValueRef<'_>)]) -> String {
    let mut names: Vec<String> = m
        .iter()
        .map(|(k, _)| match k {
            ValueRef::String(s) => s.as_str().unwrap_or("?").to_string(),
            ValueRef::Binary(b) => String::from_utf8_lossy(b).into_owned(),
            other => format!("{other}"),
        })
        .collect();
    names.sort();
    names.truncate(12);
    names.join(", ")
}

/// A msgpack number as f64.
fn number(v: &ValueRef<'_>) -> Option<f64> {
    match v {
        ValueRef::F32(f) => Some(*f as f64),
        ValueRef::F64(f) => Some(*f),
        ValueRef::Integer(i) => i.as_f64(),
        _ => None,
    }
}

/// Read one observation message.
pub fn decode_observation(
    bytes: &[u8],
    keys: &Keys,
    default_prompt: Option<&str>,
    limits: &Limits,
) -> Result<Observation, BadObservation> {
    let mut rd = bytes;
    let v = match rmpv::decode::read_value_ref_with_max_depth(&mut rd, MAX_DEPTH) {
        Ok(v) => v,
        Err(e) => return bad(format!("the message is not msgpack ({e})")),
    };
    if !rd.is_empty() {
        return bad(format!("{} bytes after the msgpack value", rd.len()));
    }
    let ValueRef::Map(m) = &v else {
        return bad("the observation must be a map (a Python dict)");
    };
    let missing = |what: &str, key: &str, flag: &str| {
        BadObservation(format!("no '{key}' in the observation ({what}; its keys: {}; see {flag})", keys_of(m)))
    };
    // The image.
    let img = lookup(m, &keys.image).ok_or_else(|| missing("the image", &keys.image, "--image-key"))?;
    let what = format!("'{}'", keys.image);
    let Some(img) = NdArray::from_value(img, &what)? else {
        return bad(format!("{what} must be a numpy array (uint8, HWC or CHW)"));
    };
    let (rgb, width, height) = image_rgb(&img, &what, limits.max_image_bytes)?;
    // The state.
    let st = lookup(m, &keys.state).ok_or_else(|| missing("the robot state", &keys.state, "--state-key"))?;
    let what = format!("'{}'", keys.state);
    let state = match NdArray::from_value(st, &what)? {
        Some(a) => {
            if a.dtype == Dtype::U8 || a.shape.iter().filter(|&&d| d != 1).count() > 1 {
                return bad(format!("{what} must be a 1-D float array, got {} of shape {:?}", a.dtype.name(), a.shape));
            }
            a.to_f32()
        }
        None => match st {
            ValueRef::Array(xs) => {
                let mut out = Vec::with_capacity(xs.len().min(limits.max_state + 1));
                for x in xs {
                    match number(x) {
                        Some(f) => out.push(f as f32),
                        None => return bad(format!("{what} must be a list of numbers")),
                    }
                }
                out
            }
            _ => return bad(format!("{what} must be a 1-D float array")),
        },
    };
    if state.is_empty() || state.len() > limits.max_state {
        return bad(format!("{what} has {} values: want 1 to {}", state.len(), limits.max_state));
    }
    if let Some(i) = state.iter().position(|x| !x.is_finite()) {
        return bad(format!("{what}[{i}] is {} (not finite)", state[i]));
    }
    // The prompt.
    let prompt = match lookup(m, &keys.prompt) {
        Some(ValueRef::String(s)) => match s.as_str() {
            Some(s) => s.to_string(),
            None => return bad(format!("'{}' is not valid UTF-8", keys.prompt)),
        },
        Some(other) => return bad(format!("'{}' must be a string, got {other}", keys.prompt)),
        None => match default_prompt {
            Some(p) => p.to_string(),
            None => return Err(missing("the instruction", &keys.prompt, "--prompt-key or --default-prompt")),
        },
    };
    if prompt.trim().is_empty() {
        return bad(format!("'{}' is empty", keys.prompt));
    }
    if prompt.len() > limits.max_prompt {
        return bad(format!("'{}' has {} bytes: at most {}", keys.prompt, prompt.len(), limits.max_prompt));
    }
    // The noise seed (lmoe's own key; absent: the server draws one).
    let noise_seed = match lookup(m, &keys.seed) {
        None | Some(ValueRef::Nil) => None,
        // A Python int, or a numpy integer scalar (`__npgeneric__` with its value in `data`).
        Some(v) => match v.as_u64().or_else(|| match v {
            ValueRef::Map(g) if get(g, "__npgeneric__").is_some() => get(g, "data").and_then(|d| d.as_u64()),
            _ => None,
        }) {
            Some(s) => Some(s),
            None => return bad(format!("'{}' must be a non-negative integer, got {v}", keys.seed)),
        },
    };
    Ok(Observation { rgb, width, height, state, prompt, noise_seed })
}

/// The image as packed RGB rows: `(H, W, 3)` as it is, `(3, H, W)` interleaved.
fn image_rgb(a: &NdArray<'_>, what: &str, max_bytes: usize) -> Result<(Vec<u8>, u32, u32), BadObservation> {
    if a.dtype != Dtype::U8 {
        return bad(format!("{what} is {}: want uint8 (openpi_client.image_tools.convert_to_uint8)", a.dtype.name()));
    }
    let (h, w, chw) = match a.shape[..] {
        [h, w, 3] => (h, w, false),
        [3, h, w] => (h, w, true),
        _ => return bad(format!("{what} has shape {:?}: want (H, W, 3) or (3, H, W)", a.shape)),
    };
    if a.data.len() > max_bytes {
        return bad(format!("{what} is {h}x{w} ({} bytes): at most {max_bytes} (--max-frame-bytes)", a.data.len()));
    }
    let side = lmoe_schema::MAX_FRAME_SIDE as usize;
    if h == 0 || w == 0 || h > side || w > side {
        return bad(format!("{what} is {h}x{w}: each side must be 1 to {side}"));
    }
    let rgb = if chw {
        let plane = h * w;
        let mut out = vec![0u8; plane * 3];
        for (i, px) in out.chunks_exact_mut(3).enumerate() {
            px.copy_from_slice(&[a.data[i], a.data[plane + i], a.data[2 * plane + i]]);
        }
        out
    } else {
        a.data.to_vec()
    };
    Ok((rgb, w as u32, h as u32))
}

/// A numpy array value as openpi-client's `unpack_array` reads it.
pub fn ndarray_f32(values: &[f32], shape: &[usize]) -> Value {
    let mut data = Vec::with_capacity(values.len() * 4);
    for v in values {
        data.extend_from_slice(&v.to_le_bytes());
    }
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (Value::Binary(b"data".to_vec()), Value::Binary(data)),
        (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
        (Value::Binary(b"shape".to_vec()), Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect())),
    ])
}

/// A map of string keys, the shape of every openpi message.
pub fn map(entries: Vec<(&str, Value)>) -> Value {
    Value::Map(entries.into_iter().map(|(k, v)| (Value::from(k), v)).collect())
}

/// A value as msgpack bytes.
pub fn encode(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    // Writing into a Vec cannot fail.
    let _ = rmpv::encode::write_value(&mut out, v);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn keys() -> Keys {
        Keys {
            image: "observation/image".into(),
            state: "observation/state".into(),
            prompt: "prompt".into(),
            seed: "noise_seed".into(),
        }
    }

    const LIMITS: Limits = Limits { max_image_bytes: 1 << 20, max_state: 32, max_prompt: 512 };

    fn nd(dtype: &str, shape: &[u64], data: Vec<u8>) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(data)),
            (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
            (Value::Binary(b"shape".to_vec()), Value::Array(shape.iter().map(|&d| Value::from(d)).collect())),
        ])
    }

    fn f32s(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    fn obs(entries: Vec<(&str, Value)>) -> Vec<u8> {
        encode(&map(entries))
    }

    fn good() -> Vec<(&'static str, Value)> {
        vec![
            ("observation/image", nd("|u1", &[2, 3, 3], (0..18).collect())),
            ("observation/state", nd("<f4", &[2], f32s(&[0.5, -1.0]))),
            ("prompt", Value::from("pick up the red block")),
        ]
    }

    fn refused(entries: Vec<(&str, Value)>) -> String {
        decode_observation(&obs(entries), &keys(), None, &LIMITS).expect_err("refused").0
    }

    #[test]
    fn an_openpi_observation_becomes_a_frame_state_and_prompt() {
        let o = decode_observation(&obs(good()), &keys(), None, &LIMITS).expect("decoded");
        assert_eq!((o.width, o.height), (3, 2));
        assert_eq!(o.rgb, (0..18).collect::<Vec<u8>>());
        assert_eq!(o.state, vec![0.5, -1.0]);
        assert_eq!(o.prompt, "pick up the red block");
        assert_eq!(o.noise_seed, None);
    }

    #[test]
    fn chw_images_are_interleaved_and_nested_keys_are_found() {
        // (3, 1, 2): planes R = [0, 1], G = [10, 11], B = [20, 21].
        let chw = nd("|u1", &[3, 1, 2], vec![0, 1, 10, 11, 20, 21]);
        let m = vec![
            ("images", map(vec![("cam_high", chw)])),
            ("state", Value::Array(vec![Value::from(1.5f64), Value::from(2i64)])),
            ("prompt", Value::from("fold")),
            ("noise_seed", Value::from(7u64)),
        ];
        let k = Keys { image: "images/cam_high".into(), state: "state".into(), ..keys() };
        let o = decode_observation(&obs(m), &k, None, &LIMITS).expect("decoded");
        assert_eq!((o.width, o.height), (2, 1));
        assert_eq!(o.rgb, vec![0, 10, 20, 1, 11, 21]);
        assert_eq!(o.state, vec![1.5, 2.0]);
        assert_eq!(o.noise_seed, Some(7));
    }

    #[test]
    fn state_of_every_float_width_reads_the_same_values() {
        let halves: Vec<u8> = [0x3800u16, 0xbc00].iter().flat_map(|h| h.to_le_bytes()).collect();
        let doubles: Vec<u8> = [0.5f64, -1.0].iter().flat_map(|d| d.to_le_bytes()).collect();
        for (dtype, data) in [("<f2", halves), ("<f8", doubles), ("<f4", f32s(&[0.5, -1.0]))] {
            let mut m = good();
            m[1].1 = nd(dtype, &[2], data);
            let o = decode_observation(&obs(m), &keys(), None, &LIMITS).expect(dtype);
            assert_eq!(o.state, vec![0.5, -1.0], "{dtype}");
        }
        assert_eq!(f16_to_f32(0x7c00), f32::INFINITY);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
    }

    #[test]
    fn every_bad_observation_is_refused_with_its_reason() {
        let e = decode_observation(b"\x81\xa1", &keys(), None, &LIMITS).unwrap_err().0;
        assert!(e.contains("not msgpack"), "{e}");
        let e = decode_observation(&encode(&Value::from(3)), &keys(), None, &LIMITS).unwrap_err().0;
        assert!(e.contains("must be a map"), "{e}");
        let mut m = good();
        m.remove(0);
        let e = refused(m);
        assert!(e.contains("no 'observation/image'") && e.contains("prompt") && e.contains("--image-key"), "{e}");
        let mut m = good();
        m[0].1 = nd("<f4", &[1, 1, 3], f32s(&[0.0; 3]));
        assert!(refused(m).contains("float32: want uint8"));
        let mut m = good();
        m[0].1 = nd("|u1", &[2, 2, 4], vec![0; 16]);
        assert!(refused(m).contains("want (H, W, 3) or (3, H, W)"));
        let mut m = good();
        m[0].1 = nd("|u1", &[2, 3, 3], vec![0; 17]);
        assert!(refused(m).contains("needs 18 bytes, the array has 17"));
        let mut m = good();
        m[0].1 = nd("|u1", &[u64::MAX, 2, 3], vec![0; 6]);
        assert!(refused(m).contains("too many"));
        let mut m = good();
        m[0].1 = nd("|u1", &[1024, 1024, 3], vec![0; 1024 * 1024 * 3]);
        assert!(refused(m).contains("--max-frame-bytes"));
        let mut m = good();
        m[1].1 = nd("<f4", &[2], f32s(&[0.5, f32::NAN]));
        let e = refused(m);
        assert!(e.contains("'observation/state'[1] is NaN"), "{e}");
        let mut m = good();
        m[1].1 = nd(">f4", &[2], f32s(&[0.5, 1.0]));
        assert!(refused(m).contains("big-endian"));
        let mut m = good();
        m[1].1 = nd("<f4", &[33], f32s(&[0.0; 33]));
        assert!(refused(m).contains("33 values: want 1 to 32"));
        let mut m = good();
        m[1].1 = nd("<f4", &[2, 2], f32s(&[0.0; 4]));
        assert!(refused(m).contains("1-D float array"));
        let mut m = good();
        m[2].1 = Value::from(5);
        assert!(refused(m).contains("'prompt' must be a string"));
        let mut m = good();
        m[2].1 = Value::from("x".repeat(513));
        assert!(refused(m).contains("513 bytes: at most 512"));
        let mut m = good();
        m.remove(2);
        assert!(refused(m).contains("--default-prompt"));
        let mut m = good();
        m.push(("noise_seed", Value::from(-3)));
        assert!(refused(m).contains("non-negative integer"));
        // Nesting beyond the bound is refused, not recursed into.
        let mut deep = Value::from(1);
        for _ in 0..100 {
            deep = Value::Array(vec![deep]);
        }
        let mut m = good();
        m.push(("deep", deep));
        assert!(refused(m).contains("not msgpack"));
    }

    #[test]
    fn a_missing_prompt_takes_the_default() {
        let mut m = good();
        m.remove(2);
        let o = decode_observation(&obs(m), &keys(), Some("wipe the table"), &LIMITS).expect("decoded");
        assert_eq!(o.prompt, "wipe the table");
    }

    #[test]
    fn responses_carry_numpy_arrays_as_openpi_reads_them() {
        let v = map(vec![("actions", ndarray_f32(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0], &[3, 2]))]);
        let bytes = encode(&v);
        let mut rd = &bytes[..];
        let back = rmpv::decode::read_value_ref(&mut rd).expect("msgpack");
        let ValueRef::Map(m) = &back else { panic!("a map") };
        let a = NdArray::from_value(get(m, "actions").expect("actions"), "actions").expect("valid").expect("array");
        assert_eq!((a.dtype, a.shape.clone()), (Dtype::F32, vec![3, 2]));
        assert_eq!(a.to_f32(), vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    }
}
