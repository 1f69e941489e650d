//! Minimal NumPy `.npy` (format 1.0/2.0/3.0) reading and writing of 2-D little-endian `float32`
//! arrays (`'<f4'`), in C order, which is what the Frangi goldens and the CLI use.

use crate::error::{Result, VisionError};
use crate::image::Plane;

const MAGIC: &[u8] = b"\x93NUMPY";

fn bad(reason: impl Into<String>) -> VisionError {
    VisionError::Format { format: ".npy", reason: reason.into() }
}

/// Parses a 2-D `<f4` C-order `.npy` into a plane (shape `(height, width)`).
pub fn from_npy_bytes(bytes: &[u8]) -> Result<Plane> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(bad("missing \\x93NUMPY magic"));
    }
    let major = bytes[6];
    let (header_len, start) = match major {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10usize),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(bad("truncated header length"));
            }
            let l = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]);
            (l as usize, 12usize)
        }
        v => return Err(bad(format!("unsupported format version {v}"))),
    };
    let end = start
        .checked_add(header_len)
        .filter(|&e| e <= bytes.len())
        .ok_or_else(|| bad("header longer than the file"))?;
    let header = std::str::from_utf8(&bytes[start..end]).map_err(|_| bad("header is not text"))?;
    let field = |key: &str| -> Result<&str> {
        let k = header.find(key).ok_or_else(|| bad(format!("header has no {key}")))?;
        Ok(header[k + key.len()..].trim_start_matches([' ', ':']))
    };
    let descr = field("'descr'")?;
    if !(descr.starts_with("'<f4'") || descr.starts_with("'float32'")) {
        return Err(bad(format!("dtype {} is not '<f4'", descr.split(',').next().unwrap_or(""))));
    }
    if !field("'fortran_order'")?.starts_with("False") {
        return Err(bad("Fortran order is not supported"));
    }
    let shape = field("'shape'")?;
    let open = shape.strip_prefix('(').ok_or_else(|| bad("shape is not a tuple"))?;
    let close = open.find(')').ok_or_else(|| bad("shape is not a tuple"))?;
    let dims: Vec<usize> = open[..close]
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| bad(format!("bad dimension {s}"))))
        .collect::<Result<_>>()?;
    let [h, w] = dims[..] else {
        return Err(bad(format!("shape {dims:?} is not 2-D")));
    };
    let n = crate::image::checked_area(w, h)?;
    let data = &bytes[end..];
    if data.len() != n.checked_mul(4).ok_or(VisionError::TooLarge { width: w, height: h })? {
        return Err(bad(format!("{h}x{w} float32 needs {} bytes, got {}", 4 * n, data.len())));
    }
    let vals = data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Plane::from_vec(w, h, vals)
}

/// Serialises a plane as a `(height, width)` `<f4` `.npy` (format 1.0), as `numpy.save` would.
pub fn to_npy_bytes(plane: &Plane) -> Vec<u8> {
    let mut header =
        format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({}, {}), }}", plane.height(), plane.width());
    // Pad so that the data starts at a multiple of 64 bytes, header ends with '\n'.
    let total = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - total % 64) % 64));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + 4 * plane.data().len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&[1, 0]);
    // The header is a few dozen bytes: it always fits in u16.
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in plane.data() {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Reads a `.npy` file.
pub fn read_npy(path: impl AsRef<std::path::Path>) -> Result<Plane> {
    from_npy_bytes(&std::fs::read(path)?)
}

/// Writes a `.npy` file.
pub fn write_npy(path: impl AsRef<std::path::Path>, plane: &Plane) -> Result<()> {
    std::fs::write(path, to_npy_bytes(plane))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn round_trip() {
        let p = Plane::from_vec(3, 2, vec![1.0, -2.0, 3.5, 0.0, 1e-7, 9.0]).unwrap();
        let b = to_npy_bytes(&p);
        assert_eq!((b.len() - 24) % 64, 0);
        assert_eq!(from_npy_bytes(&b).unwrap(), p);
        assert!(from_npy_bytes(&b[..b.len() - 1]).is_err());
        assert!(from_npy_bytes(b"\x93NUMPY\x01\x00\xff\xff").is_err());
    }

    proptest::proptest! {
        #[test]
        fn parser_never_panics(mut bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..200), magic in proptest::bool::ANY) {
            if magic && bytes.len() > 10 {
                bytes[..6].copy_from_slice(MAGIC);
                bytes[6] = 1;
            }
            let _ = from_npy_bytes(&bytes);
        }
    }
}
