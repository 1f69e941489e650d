//! Grey-level `f32` planes and decoding of JPEG, PNG and raw 8-bit buffers into them.
//!
//! Intensities keep the 0..255 scale of 8-bit input (as OpenCV's `convertTo(CV_32F)` does):
//! Farneback's regularisation constant is tuned for that scale. [`Plane::scaled`] gives the
//! 0..1 scale that scikit-image's `img_as_float` uses when a Frangi call must be reproduced.

use crate::error::{Result, VisionError};

/// A row-major single-channel `f32` image. Invariant: `data.len() == width * height`, both > 0.
#[derive(Clone, PartialEq)]
pub struct Plane {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl std::fmt::Debug for Plane {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never dump pixel buffers into logs.
        f.debug_struct("Plane").field("width", &self.width).field("height", &self.height).finish_non_exhaustive()
    }
}

pub(crate) fn checked_area(width: usize, height: usize) -> Result<usize> {
    if width == 0 || height == 0 {
        return Err(VisionError::EmptyImage { width, height });
    }
    width.checked_mul(height).filter(|&n| n <= isize::MAX as usize / 16).ok_or(VisionError::TooLarge { width, height })
}

impl Plane {
    /// A plane filled with `value`.
    pub fn filled(width: usize, height: usize, value: f32) -> Result<Self> {
        let n = checked_area(width, height)?;
        Ok(Self { width, height, data: vec![value; n] })
    }

    /// Wraps row-major values; fails if `data.len() != width * height` or a side is zero.
    pub fn from_vec(width: usize, height: usize, data: Vec<f32>) -> Result<Self> {
        let n = checked_area(width, height)?;
        if data.len() != n {
            return Err(VisionError::SizeMismatch {
                format: "f32 plane",
                width,
                height,
                expected: n,
                actual: data.len(),
            });
        }
        Ok(Self { width, height, data })
    }

    /// Internal constructor for sizes already validated.
    pub(crate) fn zeros_unchecked(width: usize, height: usize) -> Self {
        Self { width, height, data: vec![0.0; width * height] }
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Row-major pixel values.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Mutable row-major pixel values.
    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    /// Consumes the plane, returning its values.
    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }

    /// Row `y`. Panics if `y >= height` (an internal invariant, never external data).
    #[inline]
    pub fn row(&self, y: usize) -> &[f32] {
        &self.data[y * self.width..(y + 1) * self.width]
    }

    /// Mutable row `y`.
    #[inline]
    pub fn row_mut(&mut self, y: usize) -> &mut [f32] {
        let w = self.width;
        &mut self.data[y * w..(y + 1) * w]
    }

    /// Pixel at (x, y), or `None` outside the image.
    pub fn get(&self, x: usize, y: usize) -> Option<f32> {
        (x < self.width && y < self.height).then(|| self.data[y * self.width + x])
    }

    /// A copy with every value multiplied by `factor` (e.g. `1.0 / 255.0`).
    pub fn scaled(&self, factor: f32) -> Plane {
        Plane { width: self.width, height: self.height, data: self.data.iter().map(|v| v * factor).collect() }
    }
}

/// Weights used for colour to grey: ITU-R BT.601 luma, the same as OpenCV's
/// `cvtColor(COLOR_RGB2GRAY)` (0.299 R + 0.587 G + 0.114 B). Results are not rounded to integers
/// (OpenCV rounds when its output is 8-bit; here the plane is `f32`).
pub const GRAY_WEIGHTS: [f32; 3] = [0.299, 0.587, 0.114];

/// Pixel layout of a raw (undecoded) buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RawFormat {
    /// One byte per pixel.
    Gray8,
    /// Three bytes per pixel, R G B.
    Rgb8,
}

/// Converts a raw 8-bit buffer of `width x height` pixels into a grey plane (0..255 scale).
/// The byte count must match the declared size exactly.
pub fn from_raw(bytes: &[u8], width: usize, height: usize, format: RawFormat) -> Result<Plane> {
    let n = checked_area(width, height)?;
    let (channels, name) = match format {
        RawFormat::Gray8 => (1usize, "gray8"),
        RawFormat::Rgb8 => (3usize, "rgb8"),
    };
    let expected = n.checked_mul(channels).ok_or(VisionError::TooLarge { width, height })?;
    if bytes.len() != expected {
        return Err(VisionError::SizeMismatch { format: name, width, height, expected, actual: bytes.len() });
    }
    let data = match format {
        RawFormat::Gray8 => bytes.iter().map(|&b| f32::from(b)).collect(),
        RawFormat::Rgb8 => bytes.chunks_exact(3).map(rgb_to_gray).collect(),
    };
    Ok(Plane { width, height, data })
}

#[inline]
fn rgb_to_gray(p: &[u8]) -> f32 {
    GRAY_WEIGHTS[0] * f32::from(p[0]) + GRAY_WEIGHTS[1] * f32::from(p[1]) + GRAY_WEIGHTS[2] * f32::from(p[2])
}

/// The start-of-image marker every JPEG begins with.
const JPEG_SOI: [u8; 2] = [0xFF, 0xD8];

/// Checks that a JPEG is complete: its marker segments, then every scan's entropy-coded data,
/// up to the end-of-image marker (EOI). The decoder (zune-jpeg through `image`, in its lenient
/// mode) does not report a JPEG cut short: it fills the rows it never received with grey and
/// succeeds. Walking the structure finds the cut wherever it falls: segments are skipped by
/// their lengths (an EOI inside a thumbnail does not count) and inside entropy-coded data a
/// 0xFF byte is always stuffed (`FF 00`) or a restart marker, so the first real marker after a
/// scan is the next segment or the EOI. Bytes after the EOI are allowed; stray bytes between
/// segments are skipped, as decoders do. Corrupt entropy-coded data that keeps the structure is
/// not detected (the decoder decodes it as best it can).
pub fn check_jpeg_complete(bytes: &[u8]) -> Result<()> {
    let truncated = || {
        VisionError::Decode(format!(
            "the JPEG ends after {} bytes, before its end-of-image marker (truncated?); send the complete frame",
            bytes.len()
        ))
    };
    if !bytes.starts_with(&JPEG_SOI) {
        return Err(VisionError::Decode("the bytes do not start with a JPEG start-of-image marker".into()));
    }
    let mut i = JPEG_SOI.len();
    let mut scans = 0usize;
    loop {
        // The next marker: 0xFF (fill bytes and stray bytes before it skipped), then its code.
        let ff = bytes.get(i..).and_then(|rest| rest.iter().position(|&b| b == 0xFF)).ok_or_else(truncated)?;
        i += ff;
        while bytes.get(i) == Some(&0xFF) {
            i += 1;
        }
        let marker = *bytes.get(i).ok_or_else(truncated)?;
        i += 1;
        match marker {
            // End of image.
            0xD9 => {
                if scans == 0 {
                    return Err(VisionError::Decode(
                        "the JPEG ends (end-of-image marker) before any image data (no scan)".into(),
                    ));
                }
                return Ok(());
            }
            // Markers without a length: restarts, TEM, and a stuffed zero outside a scan.
            0xD0..=0xD7 | 0x01 | 0x00 => continue,
            _ => {}
        }
        let length = match bytes.get(i..i + 2) {
            Some(&[hi, lo]) => usize::from(u16::from_be_bytes([hi, lo])),
            _ => return Err(truncated()),
        };
        if length < 2 {
            return Err(VisionError::Decode(format!(
                "the JPEG segment at byte {} has length {length} (at least 2); the data is corrupt",
                i - 2
            )));
        }
        i += length;
        if i > bytes.len() {
            return Err(truncated());
        }
        if marker == 0xDA {
            // Start of scan: entropy-coded data up to the next marker that is neither a stuffed
            // 0xFF nor a restart.
            scans += 1;
            loop {
                let ff = bytes.get(i..).and_then(|rest| rest.iter().position(|&b| b == 0xFF)).ok_or_else(truncated)?;
                i += ff;
                match bytes.get(i + 1) {
                    None => return Err(truncated()),
                    Some(0x00 | 0xD0..=0xD7) => i += 2,
                    // Fill bytes before a marker.
                    Some(0xFF) => i += 1,
                    Some(_) => break,
                }
            }
        }
    }
}

/// Decodes a PNG or JPEG (format guessed from the bytes) into a grey plane (0..255 scale).
/// Grey images keep their values; colour images use [`GRAY_WEIGHTS`]; 16-bit images are scaled
/// to 0..255; alpha is ignored. A JPEG must be complete ([`check_jpeg_complete`]): one cut
/// short is a decode error, not an image with grey rows.
pub fn decode(bytes: &[u8]) -> Result<Plane> {
    if bytes.starts_with(&JPEG_SOI) {
        check_jpeg_complete(bytes)?;
    }
    // zune-jpeg (0.5, through `image`) panics on some corrupt JPEGs (an unwrap in its AVX2
    // IDCT, found by fuzzing, `crates/capsule-fuzz`): the bytes come from outside the process,
    // so the decoder's failure is the image's decode error. The decoder holds no state of ours.
    let img = std::panic::catch_unwind(|| image::load_from_memory(bytes))
        .map_err(|_| VisionError::Decode("the image decoder failed on the data (corrupt image)".into()))?
        .map_err(|e| VisionError::Decode(e.to_string()))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    checked_area(w, h)?;
    match img {
        image::DynamicImage::ImageLuma8(g) => from_raw(g.as_raw(), w, h, RawFormat::Gray8),
        image::DynamicImage::ImageLumaA8(_)
        | image::DynamicImage::ImageLuma16(_)
        | image::DynamicImage::ImageLumaA16(_) => {
            let g = img.to_luma16();
            let data = g.as_raw().iter().map(|&v| f32::from(v) / 257.0).collect();
            Plane::from_vec(w, h, data)
        }
        image::DynamicImage::ImageRgb8(rgb) => from_raw(rgb.as_raw(), w, h, RawFormat::Rgb8),
        other => {
            let rgb = other.to_rgb32f();
            let data = rgb
                .as_raw()
                .chunks_exact(3)
                .map(|p| 255.0 * (GRAY_WEIGHTS[0] * p[0] + GRAY_WEIGHTS[1] * p[1] + GRAY_WEIGHTS[2] * p[2]))
                .collect();
            Plane::from_vec(w, h, data)
        }
    }
}

/// Width and height of a PNG or JPEG from its header, without decoding the pixels.
pub fn encoded_dimensions(bytes: &[u8]) -> Result<(usize, usize)> {
    let reader = image::ImageReader::new(std::io::Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| VisionError::Decode(e.to_string()))?;
    let (w, h) = reader.into_dimensions().map_err(|e| VisionError::Decode(e.to_string()))?;
    Ok((w as usize, h as usize))
}

/// An encoded or raw frame as it arrives from outside.
#[derive(Debug, Clone, Copy)]
pub enum FrameBytes<'a> {
    /// PNG or JPEG bytes.
    Encoded(&'a [u8]),
    /// Raw pixels with a declared size.
    Raw {
        /// The pixel bytes.
        bytes: &'a [u8],
        /// Declared width.
        width: usize,
        /// Declared height.
        height: usize,
        /// Pixel layout.
        format: RawFormat,
    },
}

/// Decodes any [`FrameBytes`] into a grey plane (0..255 scale).
pub fn decode_frame(frame: FrameBytes<'_>) -> Result<Plane> {
    match frame {
        FrameBytes::Encoded(b) => decode(b),
        FrameBytes::Raw { bytes, width, height, format } => from_raw(bytes, width, height, format),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn raw_sizes_are_checked() {
        assert!(matches!(
            from_raw(&[1, 2, 3], 2, 2, RawFormat::Gray8),
            Err(VisionError::SizeMismatch { expected: 4, actual: 3, .. })
        ));
        assert!(matches!(from_raw(&[], 0, 5, RawFormat::Rgb8), Err(VisionError::EmptyImage { .. })));
        assert!(matches!(from_raw(&[0; 4], usize::MAX, 2, RawFormat::Gray8), Err(VisionError::TooLarge { .. })));
        let p = from_raw(&[10, 20, 30, 40], 2, 2, RawFormat::Gray8).unwrap();
        assert_eq!(p.data(), &[10.0, 20.0, 30.0, 40.0]);
    }

    #[test]
    fn rgb_uses_bt601_weights() {
        let p = from_raw(&[255, 0, 0, 0, 255, 0, 0, 0, 255], 3, 1, RawFormat::Rgb8).unwrap();
        let expect = [0.299 * 255.0, 0.587 * 255.0, 0.114 * 255.0];
        for (a, b) in p.data().iter().zip(expect) {
            assert!((a - b).abs() < 1e-3);
        }
    }

    #[test]
    fn garbage_is_a_decode_error() {
        assert!(matches!(decode(b"not an image"), Err(VisionError::Decode(_))));
        assert!(matches!(decode(&[]), Err(VisionError::Decode(_))));
        // A truncated PNG signature.
        assert!(matches!(decode(&[0x89, b'P', b'N', b'G']), Err(VisionError::Decode(_))));
    }

    #[test]
    fn png_round_trip() {
        let mut buf = Vec::new();
        let img = image::GrayImage::from_raw(3, 2, vec![0, 50, 100, 150, 200, 250]).unwrap();
        img.write_to(&mut std::io::Cursor::new(&mut buf), image::ImageFormat::Png).unwrap();
        let p = decode(&buf).unwrap();
        assert_eq!((p.width(), p.height()), (3, 2));
        assert_eq!(encoded_dimensions(&buf).unwrap(), (3, 2));
        assert!(encoded_dimensions(b"nope").is_err());
        assert_eq!(p.data(), &[0.0, 50.0, 100.0, 150.0, 200.0, 250.0]);
    }

    #[test]
    fn jpeg_colour_round_trip() {
        // A flat colour survives JPEG almost exactly; its grey value follows the BT.601 weights.
        let img = image::RgbImage::from_pixel(16, 8, image::Rgb([200, 100, 50]));
        let mut buf = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut buf), image::ImageFormat::Jpeg).unwrap();
        assert_eq!(encoded_dimensions(&buf).unwrap(), (16, 8));
        let p = decode(&buf).unwrap();
        assert_eq!((p.width(), p.height()), (16, 8));
        let expect = 0.299 * 200.0 + 0.587 * 100.0 + 0.114 * 50.0;
        assert!(p.data().iter().all(|&v| (v - expect).abs() < 3.0), "{:?}", &p.data()[..4]);
    }

    fn textured_jpeg(w: u32, h: u32) -> Vec<u8> {
        let data: Vec<u8> =
            (0..w * h).map(|i| ((i % w) as f32 * 0.7).sin().mul_add(60.0, 128.0 + (i / w) as f32) as u8).collect();
        let img = image::GrayImage::from_raw(w, h, data).unwrap();
        let mut buf = Vec::new();
        img.write_to(&mut std::io::Cursor::new(&mut buf), image::ImageFormat::Jpeg).unwrap();
        buf
    }

    #[test]
    fn a_truncated_jpeg_is_a_decode_error() {
        let large = textured_jpeg(320, 240);
        assert!(decode(&large).is_ok());
        // Cut to a third: the header is whole, so the size reads, but rows are missing.
        let third = &large[..large.len() / 3];
        assert_eq!(encoded_dimensions(third).unwrap(), (320, 240));
        let e = decode(third).unwrap_err();
        assert!(e.to_string().contains("before its end-of-image marker (truncated?)"), "{e}");
        // Every cut is found, down to the last byte of the end-of-image marker.
        let full = textured_jpeg(64, 48);
        for n in 2..full.len() {
            assert!(check_jpeg_complete(&full[..n]).is_err(), "a JPEG cut to {n} of {} bytes passed", full.len());
        }
        // Bytes after the end-of-image marker are allowed.
        let mut padded = full.clone();
        padded.extend([0, 0, 0]);
        assert!(decode(&padded).is_ok());
    }

    proptest::proptest! {
        #[test]
        fn decode_never_panics(bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..256)) {
            let _ = decode(&bytes);
        }

        #[test]
        fn raw_never_panics(len in 0usize..64, w in 0usize..9, h in 0usize..9, rgb in proptest::bool::ANY) {
            let bytes = vec![7u8; len];
            let fmt = if rgb { RawFormat::Rgb8 } else { RawFormat::Gray8 };
            let r = from_raw(&bytes, w, h, fmt);
            let ch = if rgb { 3 } else { 1 };
            proptest::prop_assert_eq!(r.is_ok(), w > 0 && h > 0 && len == w * h * ch);
        }
    }
}
