//! Contact sheets: one downscaled frame of every stomach x camera pair in a grid.

use image::RgbImage;

use crate::session::{Session, SessionSpec};
use crate::{CAMERAS, STOMACHS, SimError};

/// Renders frame `frame` of a level-`trajectory` session for every stomach (rows) and camera
/// (columns), each halved to 320x240, into one image.
pub fn contact_sheet(trajectory: u32, seed: u64, frame: u64) -> Result<RgbImage, SimError> {
    let (tw, th) = (320u32, 240u32);
    let mut sheet = RgbImage::new(tw * CAMERAS.len() as u32, th * STOMACHS.len() as u32);
    for (row, stomach) in STOMACHS.iter().enumerate() {
        for (col, camera) in CAMERAS.iter().enumerate() {
            let spec = SessionSpec {
                stomach: stomach.id,
                camera: camera.id,
                trajectory,
                seed,
                seconds: (frame + 1) as f64 / camera.frame_rate_hz + 1.0,
                ..SessionSpec::default()
            };
            let session = Session::new(spec)?;
            let rgb = session.frame_rgb(frame);
            let w = camera.width as usize;
            for y in 0..th {
                for x in 0..tw {
                    let mut acc = [0u32; 3];
                    for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                        let k = ((2 * y as usize + dy) * w + 2 * x as usize + dx) * 3;
                        for c in 0..3 {
                            acc[c] += u32::from(rgb[k + c]);
                        }
                    }
                    let px = acc.map(|v| ((v + 2) / 4) as u8);
                    sheet.put_pixel(col as u32 * tw + x, row as u32 * th + y, image::Rgb(px));
                }
            }
        }
    }
    Ok(sheet)
}
