//! Writes full-resolution PNGs of one frame per stomach/camera pair, for comparing renders:
//! `cargo run --release -p capsule-sim --example frame_png -- OUT_DIR [FRAME]`.
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::env::args().nth(1).unwrap_or_else(|| ".".into());
    let frame: u64 = std::env::args().nth(2).map(|s| s.parse()).transpose()?.unwrap_or(15);
    std::fs::create_dir_all(&out)?;
    for (stomach, camera) in [(0, 0), (1, 2), (2, 1), (4, 3)] {
        let spec = capsule_sim::SessionSpec { stomach, camera, trajectory: 4, seconds: 2.0, ..Default::default() };
        let s = capsule_sim::Session::new(spec)?;
        let rgb = s.frame_rgb(frame);
        let (w, h) = (s.camera().width, s.camera().height);
        let img = image::RgbImage::from_raw(w, h, rgb).ok_or("frame size")?;
        let path = format!("{out}/s{stomach}c{camera}f{frame}.png");
        img.save(&path)?;
        eprintln!("{path}");
    }
    Ok(())
}
