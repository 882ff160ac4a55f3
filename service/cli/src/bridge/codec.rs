//! How a frame crosses the link: raw (the default), PNG, JPEG or LZ4. The frame header
//! always crosses as its wire bytes; the codec is named by the Zenoh sample's encoding, so a
//! receiver needs no option to read what a sender chose.
//!
//! PNG and LZ4 are lossless (the payload comes back bit for bit; PNG packs rows, dropping a
//! stride's padding); JPEG is lossy. BGR frames are coded as if they were RGB: the codecs
//! treat the three channels alike, so the channel order comes back as it went. Decoding is
//! bounded by the header's geometry (checked first) and `max_bytes`: a sample cannot make
//! the receiver allocate more than the frame it claims to be.

use std::borrow::Cow;
use std::io::Cursor;
use std::str::FromStr;

use lmoe_schema::{FrameHeader, Pod};
use zenoh::bytes::Encoding;

/// A frame codec, as `--compress` names it: `raw`, `png`, `jpeg:Q` (Q 1-100) or `lz4`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compress {
    Raw,
    Png,
    Jpeg { quality: u8 },
    Lz4,
}

impl FromStr for Compress {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "raw" => Ok(Self::Raw),
            "png" => Ok(Self::Png),
            "lz4" => Ok(Self::Lz4),
            "jpeg" => Err("jpeg needs a quality: jpeg:Q with Q from 1 to 100 (jpeg:90, say)".into()),
            _ => match s.strip_prefix("jpeg:").map(str::parse::<u8>) {
                Some(Ok(q @ 1..=100)) => Ok(Self::Jpeg { quality: q }),
                Some(_) => Err(format!("'{s}': the jpeg quality is a number from 1 to 100")),
                None => Err(format!("'{s}': want raw, png, jpeg:Q or lz4")),
            },
        }
    }
}

impl std::fmt::Display for Compress {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Raw => f.write_str("raw"),
            Self::Png => f.write_str("png"),
            Self::Jpeg { quality } => write!(f, "jpeg:{quality}"),
            Self::Lz4 => f.write_str("lz4"),
        }
    }
}

fn lz4_encoding() -> Encoding {
    Encoding::APPLICATION_OCTET_STREAM.with_schema("lmoe-lz4-block")
}

impl Compress {
    /// The Zenoh encoding that names this codec on a sample.
    pub fn encoding(self) -> Encoding {
        match self {
            Self::Raw => Encoding::ZENOH_BYTES,
            Self::Png => Encoding::IMAGE_PNG,
            Self::Jpeg { .. } => Encoding::IMAGE_JPEG,
            Self::Lz4 => lz4_encoding(),
        }
    }
}

/// Why a frame could not be coded or decoded.
#[derive(Debug, thiserror::Error)]
pub enum CodecError {
    #[error("frame header: {0}")]
    Header(String),
    #[error("unknown frame encoding '{0}'")]
    Encoding(String),
    #[error("{codec} frame of {got} bytes where the header says {want}")]
    Size { codec: &'static str, got: usize, want: usize },
    #[error("{0} decoding: {1}")]
    Decode(&'static str, String),
    #[error("{0} encoding: {1}")]
    Encode(&'static str, String),
}

/// The rows of a frame without a stride's padding.
fn packed<'a>(h: &FrameHeader, payload: &'a [u8]) -> Cow<'a, [u8]> {
    let (row, stride) = (h.width as usize * 3, h.stride as usize);
    if stride == row {
        return Cow::Borrowed(&payload[..row * h.height as usize]);
    }
    Cow::Owned(payload.chunks(stride).take(h.height as usize).flat_map(|r| &r[..row]).copied().collect())
}

/// Header bytes and the coded payload, ready to publish. The header must have been checked
/// against `payload` (`FrameHeader::validate`).
pub fn encode(c: Compress, mut h: FrameHeader, payload: &[u8]) -> Result<Vec<u8>, CodecError> {
    h.validate(payload.len()).map_err(|e| CodecError::Header(e.to_string()))?;
    let (w, ht) = (h.width, h.height);
    let mut out = Vec::with_capacity(std::mem::size_of::<FrameHeader>() + payload.len() / 2);
    match c {
        Compress::Raw | Compress::Lz4 => {
            let n = h.stride as usize * (ht as usize - 1) + w as usize * 3;
            out.extend_from_slice(h.as_bytes());
            if c == Compress::Raw {
                out.extend_from_slice(&payload[..n]);
            } else {
                out.extend_from_slice(&lz4_flex::block::compress_prepend_size(&payload[..n]));
            }
        }
        Compress::Png | Compress::Jpeg { .. } => {
            let rows = packed(&h, payload);
            h.stride = w * 3;
            out.extend_from_slice(h.as_bytes());
            let mut cur = Cursor::new(out);
            // After the header.
            cur.set_position(std::mem::size_of::<FrameHeader>() as u64);
            let r = match c {
                Compress::Png => image::ImageEncoder::write_image(
                    image::codecs::png::PngEncoder::new_with_quality(
                        &mut cur,
                        image::codecs::png::CompressionType::Fast,
                        image::codecs::png::FilterType::Sub,
                    ),
                    &rows,
                    w,
                    ht,
                    image::ExtendedColorType::Rgb8,
                )
                .map_err(|e| CodecError::Encode("png", e.to_string())),
                Compress::Jpeg { quality } => {
                    let (w16, h16) = (u16::try_from(w), u16::try_from(ht));
                    let (Ok(w16), Ok(h16)) = (w16, h16) else {
                        return Err(CodecError::Encode("jpeg", format!("{w}x{ht} is over 65535 a side")));
                    };
                    jpeg_encoder::Encoder::new(&mut cur, quality)
                        .encode(&rows, w16, h16, jpeg_encoder::ColorType::Rgb)
                        .map_err(|e| CodecError::Encode("jpeg", e.to_string()))
                }
                _ => unreachable!("png or jpeg"),
            };
            r?;
            out = cur.into_inner();
        }
    }
    Ok(out)
}

/// The header and payload of a received sample, decoded by its encoding. The payload is
/// `stride * (height - 1) + 3 * width` bytes, at most `max_bytes`.
pub fn decode<'a>(
    enc: &Encoding,
    bytes: &'a [u8],
    max_bytes: usize,
) -> Result<(FrameHeader, Cow<'a, [u8]>), CodecError> {
    let n = std::mem::size_of::<FrameHeader>();
    let h = bytes
        .get(..n)
        .and_then(FrameHeader::from_bytes)
        .ok_or_else(|| CodecError::Header(format!("{} bytes, shorter than a frame header", bytes.len())))?;
    let body = &bytes[n..];
    // The geometry is checked before anything is allocated for it.
    let want = h.stride as u64 * (h.height as u64).saturating_sub(1) + h.width as u64 * 3;
    if want > max_bytes as u64 {
        return Err(CodecError::Header(format!("a frame of {want} bytes, over the {max_bytes} allowed")));
    }
    let want = want as usize;
    if enc == &Encoding::ZENOH_BYTES {
        h.validate(body.len()).map_err(|e| CodecError::Header(e.to_string()))?;
        return Ok((h, Cow::Borrowed(body)));
    }
    if *enc == lz4_encoding() {
        let size = body.get(..4).map(|b| u32::from_le_bytes(b.try_into().expect("4 bytes")) as usize);
        if size != Some(want) {
            return Err(CodecError::Size { codec: "lz4", got: size.unwrap_or(0), want });
        }
        let mut out = vec![0u8; want];
        let got = lz4_flex::block::decompress_into(&body[4..], &mut out)
            .map_err(|e| CodecError::Decode("lz4", e.to_string()))?;
        if got != want {
            return Err(CodecError::Size { codec: "lz4", got, want });
        }
        h.validate(out.len()).map_err(|e| CodecError::Header(e.to_string()))?;
        return Ok((h, Cow::Owned(out)));
    }
    let (codec, format) = if enc == &Encoding::IMAGE_PNG {
        ("png", image::ImageFormat::Png)
    } else if enc == &Encoding::IMAGE_JPEG {
        ("jpeg", image::ImageFormat::Jpeg)
    } else {
        return Err(CodecError::Encoding(enc.to_string()));
    };
    if h.stride != h.width * 3 {
        return Err(CodecError::Header(format!("a {codec} frame is packed, but its stride is {}", h.stride)));
    }
    let mut reader = image::ImageReader::with_format(Cursor::new(body), format);
    let mut limits = image::Limits::default();
    limits.max_image_width = Some(h.width);
    limits.max_image_height = Some(h.height);
    limits.max_alloc = Some(want as u64 * 2 + (1 << 20));
    reader.limits(limits);
    let img = reader.decode().map_err(|e| CodecError::Decode(codec, e.to_string()))?;
    if (img.width(), img.height()) != (h.width, h.height) {
        return Err(CodecError::Decode(
            codec,
            format!("{}x{} image where the header says {}x{}", img.width(), img.height(), h.width, h.height),
        ));
    }
    let out = match img {
        image::DynamicImage::ImageRgb8(b) => b.into_raw(),
        other => other.into_rgb8().into_raw(),
    };
    if out.len() != want {
        return Err(CodecError::Size { codec, got: out.len(), want });
    }
    h.validate(out.len()).map_err(|e| CodecError::Header(e.to_string()))?;
    Ok((h, Cow::Owned(out)))
}

#[cfg(test)]
mod tests {
    use super::*;
    use lmoe_schema::{PixelFormat, PROTOCOL_VERSION};

    fn frame(w: u32, h: u32, stride: u32) -> (FrameHeader, Vec<u8>) {
        let hd = FrameHeader {
            protocol: PROTOCOL_VERSION,
            format: PixelFormat::Bgr8 as u32,
            sequence: 7,
            capture_ns: 11,
            publish_ns: 12,
            width: w,
            height: h,
            stride,
            _reserved: 0,
        };
        // Smooth content, so JPEG's error is small and meaningful.
        let p = (0..stride * h).map(|i| ((i % stride) / 3 + (i / stride) * 2 + (i % 3) * 40) as u8).collect();
        (hd, p)
    }

    #[test]
    fn the_compress_option_reads_each_codec_and_refuses_the_rest() {
        assert_eq!("raw".parse(), Ok(Compress::Raw));
        assert_eq!("png".parse(), Ok(Compress::Png));
        assert_eq!("lz4".parse(), Ok(Compress::Lz4));
        assert_eq!("jpeg:90".parse(), Ok(Compress::Jpeg { quality: 90 }));
        for bad in ["jpeg", "jpeg:0", "jpeg:101", "jpeg:x", "zstd", ""] {
            assert!(bad.parse::<Compress>().is_err(), "{bad}");
        }
        assert_eq!(Compress::Jpeg { quality: 75 }.to_string(), "jpeg:75");
    }

    #[test]
    fn lossless_codecs_give_back_the_rows_bit_for_bit_and_jpeg_nearly() {
        let (h, p) = frame(33, 21, 33 * 3 + 5);
        for c in [Compress::Raw, Compress::Lz4, Compress::Png, Compress::Jpeg { quality: 95 }] {
            let wire = encode(c, h, &p).unwrap();
            let (got_h, got) = decode(&c.encoding(), &wire, 1 << 20).unwrap();
            assert_eq!(
                (got_h.sequence, got_h.width, got_h.height, got_h.format),
                (7, 33, 21, PixelFormat::Bgr8 as u32)
            );
            let s = got_h.stride as usize;
            for y in 0..21 {
                let want = &p[y * h.stride as usize..][..99];
                let row = &got[y * s..][..99];
                if matches!(c, Compress::Jpeg { .. }) {
                    let worst = want.iter().zip(row).map(|(a, b)| (*a as i32 - *b as i32).abs()).max().unwrap();
                    assert!(worst <= 24, "{c}: row {y} off by {worst}");
                } else {
                    assert_eq!(want, row, "{c}: row {y}");
                }
            }
        }
    }

    #[test]
    fn a_sample_that_lies_about_its_size_or_codec_is_refused_without_allocating_for_it() {
        let (h, p) = frame(16, 8, 48);
        let lz = encode(Compress::Lz4, h, &p).unwrap();
        // Over the receiver's bound: refused from the header alone.
        assert!(matches!(decode(&Compress::Lz4.encoding(), &lz, 100), Err(CodecError::Header(_))));
        // A size prefix that disagrees with the header.
        let mut bad = lz.clone();
        let n = std::mem::size_of::<FrameHeader>();
        bad[n..n + 4].copy_from_slice(&(1u32 << 30).to_le_bytes());
        assert!(matches!(decode(&Compress::Lz4.encoding(), &bad, 1 << 20), Err(CodecError::Size { .. })));
        // Truncated data of each codec.
        for c in [Compress::Lz4, Compress::Png, Compress::Jpeg { quality: 80 }, Compress::Raw] {
            let w = encode(c, h, &p).unwrap();
            assert!(decode(&c.encoding(), &w[..w.len() - 40], 1 << 20).is_err(), "{c}");
        }
        // A PNG whose picture is not the header's size.
        let (h2, p2) = frame(8, 8, 24);
        let mut other = encode(Compress::Png, h2, &p2).unwrap();
        other[..n].copy_from_slice(encode(Compress::Png, h, &p).unwrap()[..n].as_ref());
        assert!(matches!(decode(&Encoding::IMAGE_PNG, &other, 1 << 20), Err(CodecError::Decode("png", _))));
        // An encoding no codec owns, and a sample shorter than a header.
        assert!(matches!(decode(&Encoding::TEXT_PLAIN, &lz, 1 << 20), Err(CodecError::Encoding(_))));
        assert!(matches!(decode(&Encoding::ZENOH_BYTES, &lz[..5], 1 << 20), Err(CodecError::Header(_))));
    }
}
