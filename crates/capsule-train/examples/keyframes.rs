//! Prints the preprocessing's keyframe decision for the first frames of a session file
//! (mean flow magnitude against the reference keyframe), with the service's defaults.

use std::time::Instant;

use capsule_record::{SessionEvent, SessionReader};
use capsule_vision::settings::DEFAULT_MAX_FRAME_PIXELS;
use capsule_vision::{PreprocessSession, PreprocessSettings};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let path = std::path::Path::new(args.get(1).map(String::as_str).unwrap_or("session.mcap"));
    let frames: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(30);
    let tau: f64 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(capsule_vision::DEFAULT_TAU);
    let settings =
        PreprocessSettings { output_width: 80, output_height: 60, keyframe_threshold_px: tau, ..Default::default() };
    let config = settings.pipeline_config(DEFAULT_MAX_FRAME_PIXELS).map_err(anyhow::Error::msg)?;
    let mut session = PreprocessSession::new(config).map_err(anyhow::Error::msg)?;
    let mut n = 0;
    for event in SessionReader::open(path)? {
        if let SessionEvent::Frame(f) = event? {
            let (features, _) = session.process(&capsule_wire::vision::frame(&f), Instant::now());
            println!(
                "frame {} keyframe {} mean {:.2} px error {:?}",
                f.sequence,
                features.is_keyframe,
                features.mean_flow_magnitude_px,
                features.error.map(|e| e.message(f.sequence))
            );
            n += 1;
            if n >= frames {
                break;
            }
        }
    }
    Ok(())
}
