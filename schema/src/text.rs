//! Bounded UTF-8 text fields: a fixed byte array plus a length.

use crate::WireError;

/// The wire's length field of a text field (what a length error names).
fn length_field(field: &'static str) -> &'static str {
    match field {
        "instruction" => "instruction_len",
        "path" => "path_len",
        "camera" => "camera_len",
        "heads" => "heads_len",
        "camera_names" => "camera_name_lens",
        f => f,
    }
}

/// Write `text` into `buf`; an error when it does not fit. Returns the length.
pub fn write_text(buf: &mut [u8], text: &str, field: &'static str) -> Result<usize, WireError> {
    let b = text.as_bytes();
    if b.len() > buf.len() {
        return Err(WireError::Length { field: length_field(field), got: b.len() as u64, max: buf.len() as u64 });
    }
    buf[..b.len()].copy_from_slice(b);
    buf[b.len()..].fill(0);
    Ok(b.len())
}

/// Write as much of `text` as fits, cut at a character boundary. Returns the length.
pub fn write_text_truncated(buf: &mut [u8], text: &str) -> usize {
    let mut n = text.len().min(buf.len());
    while !text.is_char_boundary(n) {
        n -= 1;
    }
    buf[..n].copy_from_slice(&text.as_bytes()[..n]);
    buf[n..].fill(0);
    n
}

/// Read `len` bytes of `buf` as UTF-8, checking the bound.
pub fn read_text<'a>(buf: &'a [u8], len: u32, field: &'static str) -> Result<&'a str, WireError> {
    let n = len as usize;
    if n > buf.len() {
        return Err(WireError::Length { field: length_field(field), got: len as u64, max: buf.len() as u64 });
    }
    std::str::from_utf8(&buf[..n]).map_err(|_| WireError::Utf8 { field })
}

/// Write a name field (a camera's or a head set's): `""` (the default), or a name `check`
/// accepts. Returns the length.
pub(crate) fn write_name(
    buf: &mut [u8],
    name: &str,
    field: &'static str,
    check: fn(&str) -> Result<(), WireError>,
) -> Result<u32, WireError> {
    if !name.is_empty() {
        check(name)?;
    }
    Ok(write_text(buf, name, field)? as u32)
}

/// Read a name field written by [`write_name`], checking its bound, UTF-8 and, unless empty,
/// `check`.
pub(crate) fn read_name<'a>(
    buf: &'a [u8],
    len: u32,
    field: &'static str,
    check: fn(&str) -> Result<(), WireError>,
) -> Result<&'a str, WireError> {
    let name = read_text(buf, len, field)?;
    if !name.is_empty() {
        check(name)?;
    }
    Ok(name)
}
