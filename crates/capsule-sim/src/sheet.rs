//! Contact sheets: one downscaled frame of every stomach x camera pair in a grid.

use image::RgbImage;

use crate::session::{Session, SessionSpec};
use crate::{CAMERAS, STOMACHS, SimError};

/// Renders frame `frame` of a level-`trajectory` session for every stomach (rows) and camera
/// (columns), each halved to 320x240, into one image, on `threads` threads; `on_tile` is called
/// after each of the `STOMACHS.len() * CAMERAS.len()` tiles (for a progress bar).
pub fn contact_sheet(
    trajectory: u32,
    seed: u64,
    frame: u64,
    threads: usize,
    on_tile: &(dyn Fn() + Sync),
) -> Result<RgbImage, SimError> {
    if frame > 30 * 3600 {
        return Err(SimError::InvalidOption {
            option: "frame",
            reason: format!("must be at most {}, got {frame}", 30 * 3600),
        });
    }
    let (tw, th) = (320u32, 240u32);
    let tiles: Vec<(usize, usize)> =
        (0..STOMACHS.len()).flat_map(|row| (0..CAMERAS.len()).map(move |col| (row, col))).collect();
    let render = |&(row, col): &(usize, usize)| -> Result<Vec<u8>, SimError> {
        let camera = &CAMERAS[col];
        let spec = SessionSpec {
            stomach: STOMACHS[row].id,
            camera: camera.id,
            trajectory,
            seed,
            seconds: (frame + 1) as f64 / camera.frame_rate_hz + 1.0,
            ..SessionSpec::default()
        };
        let rgb = Session::new(spec)?.frame_rgb(frame);
        on_tile();
        Ok(rgb)
    };
    let per_thread = tiles.len().div_ceil(threads.max(1));
    let rendered: Vec<Result<Vec<u8>, SimError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = tiles
            .chunks(per_thread)
            .map(|chunk| scope.spawn(move || chunk.iter().map(render).collect::<Vec<_>>()))
            .collect();
        handles
            .into_iter()
            .flat_map(|h| h.join().unwrap_or_else(|_| vec![Err(SimError::Encode("a render thread panicked".into()))]))
            .collect()
    });
    let mut sheet = RgbImage::new(tw * CAMERAS.len() as u32, th * STOMACHS.len() as u32);
    for (&(row, col), rgb) in tiles.iter().zip(rendered) {
        let rgb = rgb?;
        let w = CAMERAS[col].width as usize;
        for y in 0..th {
            for x in 0..tw {
                let mut acc = [0u32; 3];
                for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                    let k = ((2 * y as usize + dy) * w + 2 * x as usize + dx) * 3;
                    for (a, v) in acc.iter_mut().zip(&rgb[k..k + 3]) {
                        *a += u32::from(*v);
                    }
                }
                let px = acc.map(|v| ((v + 2) / 4) as u8);
                sheet.put_pixel(col as u32 * tw + x, row as u32 * th + y, image::Rgb(px));
            }
        }
    }
    Ok(sheet)
}
