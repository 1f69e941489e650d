//! The byte format of a tracking stream's checkpoint ([`crate::TrackSession::checkpoint`],
//! [`crate::TrackSession::resume`]): an opaque blob a client keeps and hands back to continue a
//! stream elsewhere (another replica, after a crash) exactly where it was.
//!
//! Layout, version 1, every number little-endian, [`STATE_LEN`] bytes in all:
//!
//! ```text
//! offset  size  field
//!      0     4  magic "CMTS"
//!      4     4  version (u32, FORMAT_VERSION)
//!      8     8  fingerprint of the stream's setup and solver settings (u64, FNV-1a)
//!     16     4  channels of the stream's layout (u32)
//!     20     4  coils of the stream (u32)
//!     24     4  flags (u32): 1 order reference, 2 tracker prior, 4 self-calibration,
//!                            8 self-calibration clock
//!     28     8  last fitted sample's sequence (u64)
//!     36     8  its timestamp, ns (u64)
//!     44     8  samples the tracker saw (u64)
//!     52    56  tracker prior: position (3), axis (3), strength (f64)
//!    108     8  self-calibration: fits learnt from (u64)
//!    116  1160  then scale^2, clock (s), psi (11), vector (11), information (11 x 11,
//!               column-major) (f64)
//!   1276     8  FNV-1a 64 of the bytes before it
//! ```
//!
//! Absent parts (no prior, calibration off) are zeros with their flag clear. Decoding checks
//! the length first (the format has no variable part), then the magic, the version, the
//! checksum, the flags and that every number is finite: bytes from outside never panic, and a
//! damaged blob is refused rather than restored into a wrong state.

use nalgebra::{Unit, Vector3};

use crate::selfcal::{STATE_UNKNOWNS as G, SelfCalState};
use crate::solver::MagnetPose;

/// The format this build writes and the only one it reads.
pub const FORMAT_VERSION: u32 = 1;
const MAGIC: [u8; 4] = *b"CMTS";
/// The size of every checkpoint of [`FORMAT_VERSION`], bytes.
pub const STATE_LEN: usize = 52 + 7 * 8 + 8 + (2 + 2 * G + G * G) * 8 + 8;
/// A bound a receiver can check before decoding anything (every version so far is
/// [`STATE_LEN`] bytes).
pub const MAX_STATE_BYTES: usize = 4096;

const HAS_ORDER: u32 = 1;
const HAS_PRIOR: u32 = 2;
const HAS_SELFCAL: u32 = 4;
const HAS_CLOCK: u32 = 8;

/// Why a checkpoint cannot be restored.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StateError {
    /// Larger than any checkpoint.
    #[error("it is {len} bytes, over the limit of {MAX_STATE_BYTES}: it is not a checkpoint of this localizer")]
    TooLarge { len: usize },
    /// Not a checkpoint of this localizer at all.
    #[error("it is not a checkpoint of this localizer (no CMTS magic)")]
    NotAState,
    /// Written by another version of the format.
    #[error(
        "it has format version {0} and this localizer reads version {FORMAT_VERSION}: resume on a replica of the \
         version that took it, or start the stream without resume_state"
    )]
    Version(u32),
    /// The length does not match its version.
    #[error("it is {len} bytes where version {FORMAT_VERSION} has {STATE_LEN}: it is truncated or padded")]
    Length { len: usize },
    /// The checksum does not match: damaged.
    #[error("its checksum does not match: it was damaged")]
    Checksum,
    /// Flags this version does not define.
    #[error("it has unknown flags {0:#x}")]
    Flags(u32),
    /// A number is NaN or infinite (or an axis not a unit vector).
    #[error("its {0} is not finite (or not a unit axis)")]
    NonFinite(&'static str),
    /// Taken on a stream with another layout size.
    #[error(
        "it was taken on a stream of {state} channels and this start's layout has {start}: resume with the start \
         the checkpoint was taken with"
    )]
    Channels { state: usize, start: usize },
    /// Taken with the self-calibration on and resumed with it off, or the reverse.
    #[error(
        "it was taken with the self-calibration {} and this start has it {}: resume with the same options",
        on_off(.state), on_off(.start)
    )]
    SelfCalibration { state: bool, start: bool },
    /// Taken on a stream with another layout, coils, magnet or solver settings.
    #[error(
        "it was taken on a stream with another layout, coils, magnet or solver options (fingerprints {state:016x} \
         and {start:016x}): resume with the start the checkpoint was taken with"
    )]
    Fingerprint { state: u64, start: u64 },
}

fn on_off(on: &bool) -> &'static str {
    if *on { "on" } else { "off" }
}

/// What a checkpoint holds, decoded.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct TrackState {
    pub(crate) fingerprint: u64,
    pub(crate) channels: usize,
    pub(crate) coils: usize,
    /// Sequence and timestamp of the last fitted sample.
    pub(crate) last: Option<(u64, u64)>,
    pub(crate) samples: u64,
    pub(crate) prior: Option<MagnetPose>,
    pub(crate) selfcal: Option<SelfCalState>,
}

/// FNV-1a, 64 bits: a checksum and a fingerprint, not a defence against forgery (a client can
/// only damage its own stream with a forged state).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Fnv(u64);

impl Default for Fnv {
    fn default() -> Self {
        Self(0xcbf2_9ce4_8422_2325)
    }
}

impl Fnv {
    pub(crate) fn bytes(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 ^= u64::from(*b);
            self.0 = self.0.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }

    pub(crate) fn f64(&mut self, v: f64) {
        self.bytes(&v.to_bits().to_le_bytes());
    }

    pub(crate) fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }

    pub(crate) fn finish(self) -> u64 {
        self.0
    }
}

fn put_u32(out: &mut Vec<u8>, v: u32) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_u64(out: &mut Vec<u8>, v: u64) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn put_f64s(out: &mut Vec<u8>, values: &[f64]) {
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

/// Encodes `state` ([`STATE_LEN`] bytes).
pub(crate) fn encode(state: &TrackState) -> Vec<u8> {
    let mut out = Vec::with_capacity(STATE_LEN);
    out.extend_from_slice(&MAGIC);
    put_u32(&mut out, FORMAT_VERSION);
    put_u64(&mut out, state.fingerprint);
    put_u32(&mut out, u32::try_from(state.channels).unwrap_or(u32::MAX));
    put_u32(&mut out, u32::try_from(state.coils).unwrap_or(u32::MAX));
    let clock = state.selfcal.as_ref().is_some_and(|s| s.last_time_s.is_some());
    let flag = |on: bool, bit: u32| if on { bit } else { 0 };
    let flags = flag(state.last.is_some(), HAS_ORDER)
        | flag(state.prior.is_some(), HAS_PRIOR)
        | flag(state.selfcal.is_some(), HAS_SELFCAL)
        | flag(clock, HAS_CLOCK);
    put_u32(&mut out, flags);
    let (seq, ts) = state.last.unwrap_or((0, 0));
    put_u64(&mut out, seq);
    put_u64(&mut out, ts);
    put_u64(&mut out, state.samples);
    match &state.prior {
        Some(p) => {
            let a = p.axis.into_inner();
            put_f64s(&mut out, &[p.position.x, p.position.y, p.position.z, a.x, a.y, a.z, p.strength]);
        }
        None => put_f64s(&mut out, &[0.0; 7]),
    }
    match &state.selfcal {
        Some(s) => {
            put_u64(&mut out, s.updates);
            put_f64s(&mut out, &[s.scale2, s.last_time_s.unwrap_or(0.0)]);
            put_f64s(&mut out, &s.psi);
            put_f64s(&mut out, &s.rhs);
            put_f64s(&mut out, &s.info);
        }
        None => {
            put_u64(&mut out, 0);
            put_f64s(&mut out, &[0.0; 2 + 2 * G + G * G]);
        }
    }
    let mut sum = Fnv::default();
    sum.bytes(&out);
    put_u64(&mut out, sum.finish());
    out
}

/// Reads fixed-size fields in order; every read is bounds-checked (the length was checked
/// first, so a short read is a bug, reported as a wrong length rather than a panic).
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> Result<[u8; N], StateError> {
        let end = self.at + N;
        let chunk = self.bytes.get(self.at..end).ok_or(StateError::Length { len: self.bytes.len() })?;
        self.at = end;
        <[u8; N]>::try_from(chunk).map_err(|_| StateError::Length { len: self.bytes.len() })
    }

    fn u32(&mut self) -> Result<u32, StateError> {
        self.take::<4>().map(u32::from_le_bytes)
    }

    fn u64(&mut self) -> Result<u64, StateError> {
        self.take::<8>().map(u64::from_le_bytes)
    }

    fn f64(&mut self, what: &'static str) -> Result<f64, StateError> {
        let v = f64::from_le_bytes(self.take::<8>()?);
        if v.is_finite() { Ok(v) } else { Err(StateError::NonFinite(what)) }
    }

    fn f64s<const N: usize>(&mut self, what: &'static str) -> Result<[f64; N], StateError> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64(what)?;
        }
        Ok(out)
    }
}

/// Decodes a checkpoint; never panics, whatever the bytes.
pub(crate) fn decode(bytes: &[u8]) -> Result<TrackState, StateError> {
    let len = bytes.len();
    if len > MAX_STATE_BYTES {
        return Err(StateError::TooLarge { len });
    }
    if bytes.get(..4) != Some(&MAGIC[..]) {
        return Err(StateError::NotAState);
    }
    let mut r = Reader { bytes, at: 4 };
    let version = r.u32().map_err(|_| StateError::NotAState)?;
    if version != FORMAT_VERSION {
        return Err(StateError::Version(version));
    }
    if len != STATE_LEN {
        return Err(StateError::Length { len });
    }
    let (body, sum) = bytes.split_at(STATE_LEN - 8);
    let mut check = Fnv::default();
    check.bytes(body);
    if sum != check.finish().to_le_bytes().as_slice() {
        return Err(StateError::Checksum);
    }
    let fingerprint = r.u64()?;
    let channels = r.u32()? as usize;
    let coils = r.u32()? as usize;
    let flags = r.u32()?;
    if flags & !(HAS_ORDER | HAS_PRIOR | HAS_SELFCAL | HAS_CLOCK) != 0 {
        return Err(StateError::Flags(flags));
    }
    let (seq, ts) = (r.u64()?, r.u64()?);
    let samples = r.u64()?;
    let p = r.f64s::<7>("tracker prior")?;
    let updates = r.u64()?;
    let [scale2, clock] = r.f64s::<2>("self-calibration scale or clock")?;
    let psi = r.f64s::<G>("self-calibration estimate")?;
    let rhs = r.f64s::<G>("self-calibration vector")?;
    let info = r.f64s::<{ G * G }>("self-calibration information")?;
    let prior = if flags & HAS_PRIOR != 0 {
        let axis = Vector3::new(p[3], p[4], p[5]);
        // A unit axis, as written: kept bit for bit (normalizing again could change the last bit).
        if (axis.norm() - 1.0).abs() > 1e-9 {
            return Err(StateError::NonFinite("tracker prior axis"));
        }
        Some(MagnetPose { position: Vector3::new(p[0], p[1], p[2]), axis: Unit::new_unchecked(axis), strength: p[6] })
    } else {
        None
    };
    let selfcal = (flags & HAS_SELFCAL != 0).then_some(SelfCalState {
        info,
        rhs,
        psi,
        scale2,
        last_time_s: (flags & HAS_CLOCK != 0).then_some(clock),
        updates,
    });
    Ok(TrackState {
        fingerprint,
        channels,
        coils,
        last: (flags & HAS_ORDER != 0).then_some((seq, ts)),
        samples,
        prior,
        selfcal,
    })
}
