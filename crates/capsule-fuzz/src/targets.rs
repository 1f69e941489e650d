//! The fuzz targets. Each takes arbitrary bytes, returns whether the input was accepted (a
//! valid value came out), and panics only when an invariant is broken: that is a finding.

use std::io::Cursor;
use std::path::Path;
use std::sync::OnceLock;

use capsule_magnetics::track::RejectKind as SampleRejectKind;
use capsule_magnetics::{SensorArray, SolverSettings, TrackSession, TrackStart};
use capsule_proto::v1;
use capsule_record::{SessionEvent, SessionReader};
use capsule_service::auth::Tokens;
use capsule_vision::session::{frame_bytes, rejection};
use capsule_vision::settings::DEFAULT_MAX_FRAME_PIXELS;
use capsule_vision::{PreprocessSession, PreprocessSettings, RejectKind, decode_frame, encoded_dimensions};
use capsule_wire::{geometry, magnetics, vision};
use prost::Message;

/// Largest frame the harnesses let through, pixels (the service's default is 1920x1080): what
/// one input may make the decoders allocate is bounded by it.
pub const FRAME_MAX_PIXELS: u64 = 1 << 16;

/// Most solver iterations a harness lets a fuzzed message ask for (a client may ask for up to
/// `u32::MAX`; that cost is the service's limits' business, not the decoders').
pub const MAX_FUZZ_ITERATIONS: u32 = 20;

/// The most bytes one input of `len` bytes may allocate at once in `target` (checked by the
/// tests under the counting allocator; libFuzzer runs use `-malloc_limit_mb`).
pub fn allocation_budget(target: &str, len: usize) -> usize {
    let base = match target {
        // Decoding a frame of FRAME_MAX_PIXELS: the decoder's buffers and the grey plane. Not
        // tighter: zune-jpeg allocates 46 MB on a corrupt 684-byte JPEG of 17x9 pixels
        // (`tests/data/fuzz/frame/found-jpeg-idct-panic`, before it panics), so the bound it
        // keeps is this one.
        "frame" | "wire" | "mcap" => 64 << 20,
        _ => 1 << 20,
    };
    base + 64 * len
}

/// The message kinds of the `wire` target, by selector byte (modulo their count).
pub const WIRE_KINDS: [&str; 8] =
    ["TrackStart", "LocateRequest", "HallSample", "Frame", "PreprocessConfig", "MagneticPose", "QuantizedFlow", "Pose"];

/// A protobuf message a client sends, decoded, converted and validated as the services do.
pub fn wire(data: &[u8]) -> bool {
    let Some((&selector, body)) = data.split_first() else { return false };
    match usize::from(selector) % WIRE_KINDS.len() {
        0 => v1::TrackStart::decode(body).is_ok_and(|s| track_start(&magnetics::track_start(&s), &s.resume_state)),
        1 => v1::LocateRequest::decode(body).is_ok_and(|r| locate_request(&r)),
        2 => v1::HallSample::decode(body).is_ok_and(|s| hall_sample(&s)),
        3 => v1::Frame::decode(body).is_ok_and(|f| frame_message(&f, FRAME_MAX_PIXELS)),
        4 => v1::PreprocessConfig::decode(body).is_ok_and(|c| preprocess_config(&c)),
        5 => v1::MagneticPose::decode(body).is_ok_and(|m| magnetic_pose(&m)),
        6 => v1::QuantizedFlow::decode(body).is_ok_and(|q| quantized_flow(&q)),
        _ => v1::Pose::decode(body).is_ok_and(|p| pose(&p)),
    }
}

fn capped(mut start: TrackStart) -> TrackStart {
    let options = start.options.get_or_insert_with(Default::default);
    options.max_iterations = Some(options.max_iterations.unwrap_or(MAX_FUZZ_ITERATIONS).min(MAX_FUZZ_ITERATIONS));
    start
}

/// A start, and its `resume_state` if it has one (restored as the service does: refused with
/// a typed error, never a panic).
fn track_start(start: &TrackStart, resume_state: &[u8]) -> bool {
    let start = capped(start.clone());
    if resume_state.is_empty() {
        return TrackSession::from_start(&start, &SolverSettings::default()).is_ok();
    }
    match TrackSession::resume(&start, &SolverSettings::default(), resume_state) {
        Ok(session) => {
            assert_eq!(session.checkpoint().len(), capsule_magnetics::checkpoint::STATE_LEN);
            true
        }
        Err(e) => {
            assert!(!e.to_string().is_empty());
            false
        }
    }
}

fn locate_request(r: &v1::LocateRequest) -> bool {
    let Ok(request) = magnetics::locate_request(r) else { return false };
    // What `capsule_magnetics::track::locate` checks before it fits, then one fit of the sample
    // (iterations capped).
    let start = TrackStart {
        layout: request.sample.layout.clone().or_else(|| request.layout.clone()),
        coils: request.coils.clone(),
        magnet: request.magnet,
        options: request.options,
    };
    if let Some(g) = &request.initial_guess
        && let Ok(p) = capsule_magnetics::track::initial_guess(g, 0.1)
    {
        assert!(p.position.iter().all(|v| v.is_finite()), "an accepted initial guess is finite: {p:?}");
        assert!((p.axis.norm() - 1.0).abs() < 1e-9, "an accepted initial guess has a unit axis: {p:?}");
    }
    let Ok(mut session) = TrackSession::from_start(&capped(start), &SolverSettings::default()) else { return false };
    fit(&mut session, &request.sample)
}

fn fit(session: &mut TrackSession, sample: &capsule_magnetics::HallSample<'_>) -> bool {
    match session.process(sample) {
        Ok(fit) => {
            let e = &fit.estimate;
            assert!((e.pose.axis.norm() - 1.0).abs() < 1e-6, "a fit's axis is unit: {e:?}");
            let wire = magnetics::pose_to_proto(e, sample.sequence, sample.timestamp_ns, fit.latency_ns);
            let n = e.covariance.nrows();
            assert_eq!(wire.covariance.len(), n * n, "the wire covariance is {n}x{n}");
            let _ = magnetics::magnetic_fix(&wire);
            true
        }
        Err(e) => {
            assert!(matches!(e.kind, SampleRejectKind::InvalidArgument | SampleRejectKind::FailedPrecondition));
            assert!(!e.message(sample.sequence).is_empty());
            false
        }
    }
}

/// A tracking session over the default 8x8 grid, known moment, iterations capped.
fn grid_session() -> &'static TrackSession {
    static SESSION: OnceLock<TrackSession> = OnceLock::new();
    SESSION.get_or_init(|| {
        let layout = magnetics::layout_to_proto(&SensorArray::default_hall_8x8(), "hall-8x8", None);
        let start = v1::TrackStart {
            layout: Some(layout),
            magnet: Some(v1::MagnetDescription { moment_am2: 0.178, fit_moment: false }),
            ..Default::default()
        };
        match TrackSession::from_start(&capped(magnetics::track_start(&start)), &SolverSettings::default()) {
            Ok(s) => s,
            Err(e) => panic!("the harness's own start is refused: {e}"),
        }
    })
}

fn hall_sample(s: &v1::HallSample) -> bool {
    let mut session = grid_session().clone();
    fit(&mut session, &magnetics::hall_sample(s))
}

fn preprocess_config(c: &v1::PreprocessConfig) -> bool {
    if let Ok(s) = vision::settings_from_proto(c) {
        let _ = s.pipeline_config(DEFAULT_MAX_FRAME_PIXELS);
    }
    let Ok(settings) = vision::settings_over(&PreprocessSettings::default(), Some(c)) else { return false };
    // As the preprocessing service starts a stream: the settings' checks, then the pipeline's
    // own (a singular polynomial basis, say: an error too, named, not a panic).
    let Ok(config) = settings.pipeline_config(DEFAULT_MAX_FRAME_PIXELS) else { return false };
    if PreprocessSession::new(config).is_err() {
        return false;
    }
    // An accepted configuration reads back as itself.
    let back = vision::settings_from_proto(&vision::settings_to_proto(&settings));
    assert!(back.is_ok_and(|b| b == settings), "accepted settings do not round-trip: {settings:?}");
    true
}

fn magnetic_pose(m: &v1::MagneticPose) -> bool {
    let identity = capsule_geometry::Pose::identity();
    let _ = magnetics::camera_from_magnetic(m, &identity, None);
    if let Some((p, a)) = magnetics::fit_position_axis(m) {
        assert!(p.iter().all(|v| v.is_finite()) && (a.norm() - 1.0).abs() < 1e-9);
    }
    let Some(fix) = magnetics::magnetic_fix(m) else { return false };
    assert!(fix.covariance().iter().all(|v| v.is_finite()), "an accepted fix has a finite covariance");
    true
}

fn quantized_flow(q: &v1::QuantizedFlow) -> bool {
    let mut accepted = false;
    for (w, h, bins, range) in [(q.width as usize, q.height as usize, q.bins, 8.0), (160, 120, 1024, 8.0)] {
        if let Ok(planar) = vision::flow_to_planar(q, w, h, bins, range) {
            assert_eq!(planar.len(), 2 * w * h);
            assert!(planar.iter().all(|&v| v >= 0.0 && v < bins as f32), "a planar bin is out of range");
            accepted = true;
        }
    }
    accepted
}

fn pose(p: &v1::Pose) -> bool {
    let recorded = geometry::pose_from_proto(p);
    if let Some(r) = &recorded {
        assert!(r.translation.vector.iter().all(|v| v.is_finite()));
        assert!((r.rotation.norm() - 1.0).abs() < 1e-9);
    }
    match geometry::checked_pose(p, "pose") {
        Ok(c) => {
            assert!(recorded.is_some(), "a client pose is accepted but not as a recorded one: {p:?}");
            assert!((c.rotation.norm() - 1.0).abs() < 1e-9);
            true
        }
        Err(e) => {
            assert!(e.starts_with("pose."), "the error names the field: {e}");
            false
        }
    }
}

/// `frame`'s input: encoding byte, width and height (u16 little-endian), then the frame's
/// bytes. Width and height 0 with an encoded frame take the header's size, so that fuzzed
/// bytes reach the decoders.
pub fn frame(data: &[u8]) -> bool {
    let (encoding, width, height, bytes) = match data {
        [e, w0, w1, h0, h1, rest @ ..] => (
            i32::from(*e % 8),
            u32::from(u16::from_le_bytes([*w0, *w1])),
            u32::from(u16::from_le_bytes([*h0, *h1])),
            rest,
        ),
        _ => return false,
    };
    let (mut w, mut h) = (width, height);
    let encoded = [v1::FrameEncoding::Jpeg as i32, v1::FrameEncoding::Png as i32].contains(&encoding);
    if encoded
        && (w, h) == (0, 0)
        && let Ok((hw, hh)) = encoded_dimensions(bytes)
    {
        w = u32::try_from(hw).unwrap_or(u32::MAX);
        h = u32::try_from(hh).unwrap_or(u32::MAX);
    }
    let f = v1::Frame { sequence: 1, timestamp_ns: 0, encoding, width: w, height: h, data: bytes.to_vec() };
    frame_message(&f, FRAME_MAX_PIXELS)
}

/// A wire frame through the checks and the decoder, as the preprocessing pipeline takes it.
pub fn frame_message(f: &v1::Frame, max_pixels: u64) -> bool {
    let domain = vision::frame(f);
    let bytes = match frame_bytes(&domain, max_pixels) {
        Ok(b) => b,
        Err(e) => {
            assert_ne!(e.kind, RejectKind::Internal, "{}", e.detail);
            return false;
        }
    };
    match decode_frame(bytes) {
        Ok(plane) => {
            assert_eq!(
                (plane.width(), plane.height()),
                (f.width as usize, f.height as usize),
                "the decoded frame's size differs from the declared (and header) size"
            );
            assert_eq!(plane.data().len(), plane.width() * plane.height());
            assert!(
                plane.data().iter().all(|v| (0.0..=255.001).contains(v)),
                "a decoded pixel is outside 0..255 (or not finite)"
            );
            true
        }
        Err(e) => {
            let r = rejection(&e);
            assert_ne!(r.kind, RejectKind::Internal, "a decode failure is not a frame rejection: {e}");
            false
        }
    }
}

/// A session file, read to its end; every frame it holds is checked and decoded.
pub fn mcap(data: &[u8]) -> bool {
    let Ok(mut reader) = SessionReader::new(Cursor::new(data)) else { return false };
    let _ = reader.header();
    let mut events = 0usize;
    let mut clean = true;
    for event in reader.by_ref() {
        match event {
            Ok(SessionEvent::Frame(f)) => {
                frame_message(&f, FRAME_MAX_PIXELS);
            }
            Ok(_) => {}
            Err(e) => {
                assert!(!e.to_string().is_empty());
                clean = false;
                break;
            }
        }
        events += 1;
        assert!(events <= data.len(), "more events than bytes");
    }
    assert!(reader.next().is_none(), "the reader yields more after an error or its end");
    clean
}

/// TUM text (bytes that are not UTF-8 are refused before parsing, as `read_tum` does).
pub fn tum(data: &[u8]) -> bool {
    let Ok(text) = std::str::from_utf8(data) else { return false };
    match capsule_geometry::read_tum_str(text, Path::new("fuzz.tum")) {
        Ok(t) => {
            assert!(!t.is_empty());
            let poses = t.poses();
            assert!(poses.windows(2).all(|w| w[0].timestamp_s < w[1].timestamp_s), "timestamps do not increase");
            for p in poses {
                assert!(p.timestamp_s.is_finite());
                assert!(p.pose.translation.vector.iter().all(|v| v.is_finite()));
                assert!((p.pose.rotation.norm() - 1.0).abs() < 1e-9, "a rotation is not unit");
            }
            true
        }
        Err(e) => {
            assert!(e.to_string().starts_with("fuzz.tum"), "the error names the file: {e}");
            false
        }
    }
}

/// The identity and token the `tokens` target checks headers against.
pub const FUZZ_TOKEN: &str = "capsule-fuzz-token";

fn known_tokens() -> &'static Tokens {
    static TOKENS: OnceLock<Tokens> = OnceLock::new();
    TOKENS.get_or_init(|| {
        let line = format!("fuzz stream {}\n", capsule_service::auth::token_hash_line(FUZZ_TOKEN));
        match Tokens::parse(&line) {
            Ok(t) => t,
            Err(e) => panic!("the harness's token file is refused: {e}"),
        }
    })
}

/// First line: an `authorization` header value, checked on a stream call against a file
/// listing [`FUZZ_TOKEN`]; the rest: a token file.
pub fn tokens(data: &[u8]) -> bool {
    let Ok(text) = std::str::from_utf8(data) else { return false };
    let (header, file) = text.split_once('\n').unwrap_or((text, ""));
    let path = "/capsule.v1.Fusion/Localize";
    // The header line as a method path too (paths come from outside as well).
    let _ = capsule_service::auth::required_scope(header);
    match known_tokens().authorize(path, Some(header)) {
        Ok(identity) => {
            assert!(identity.is_some_and(|i| i.name == "fuzz"), "a header other than the token's was accepted");
        }
        Err(status) => assert!(!status.message().is_empty()),
    }
    match Tokens::parse(file) {
        Ok(t) => {
            let _ = format!("{t:?}");
            let _ = t.authorize(path, Some(header));
            true
        }
        Err(e) => {
            assert!(!e.is_empty());
            false
        }
    }
}
