//! Inputs the fuzzers found, each with what it broke (and the fix), kept as tests. Every one
//! also sits in the committed corpus (`tests/data/fuzz/<target>/found-*`).
#![allow(clippy::unwrap_used)]

use capsule_fuzz::alloc::{CountingAlloc, peak_bytes};
use capsule_fuzz::targets;

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";

/// A session file of 25 bytes whose first record claims 60 MB (under the reader's 64 MiB
/// record limit). The reader handed mcap a buffer of the whole claimed length before reading
/// anything: 60 MB allocated for a 25-byte file. Fixed: the buffer grows as bytes arrive (1 MiB
/// reads), so a corrupt length costs what the file holds.
#[test]
fn a_record_length_past_the_file_allocates_what_the_file_holds() {
    let mut file = MCAP_MAGIC.to_vec();
    file.push(0x01); // a Header record
    file.extend(60_000_000u64.to_le_bytes());
    file.extend(b"profile!");
    let (accepted, peak) = peak_bytes(|| targets::mcap(&file));
    assert!(!accepted);
    assert!(peak < 4 << 20, "a {}-byte file allocated {peak} bytes", file.len());
    let (opened, _) = peak_bytes(|| capsule_record::SessionReader::new(std::io::Cursor::new(&file)).is_ok());
    assert!(!opened);
}

/// A 44-byte session file whose schema record declares a 4 GiB name. mcap's parser reserved
/// the declared length before reading it: 4 GiB allocated (virtual memory; an abort where the
/// allocation fails). Found by `mcap_mutated_sessions` (a byte removed from a seed shifted a
/// length). Fixed: the reader checks every length prefix of the records it parses against the
/// record's size first (and skips the records it does not use unparsed).
#[test]
fn a_string_length_past_its_record_is_refused_before_allocating() {
    let mut file = MCAP_MAGIC.to_vec();
    file.push(0x01); // Header: profile "", library ""
    file.extend(8u64.to_le_bytes());
    file.extend([0u8; 8]);
    file.push(0x03); // Schema: id 1, a name of 0xFFFF_FFF0 bytes in a record of 10
    file.extend(10u64.to_le_bytes());
    file.extend(1u16.to_le_bytes());
    file.extend(0xFFFF_FFF0u32.to_le_bytes());
    file.extend(b"name");
    let (result, peak) = peak_bytes(|| capsule_record::SessionReader::new(std::io::Cursor::new(&file)).map(|_| ()));
    assert!(peak < 4 << 20, "a {}-byte file allocated {peak} bytes", file.len());
    let e = result.unwrap_err().to_string();
    assert!(e.contains("declares a field of 4294967280 bytes"), "{e}");
}

/// A 49-byte session file with an attachment record that ends where its CRC should be. mcap's
/// `parse_record` (0.26) slices `body[header..len - 4]` without checking the CRC fits, and
/// panicked ("slice index starts at 32 but ends at 28") outside the reader's guard, so the
/// panic reached the reader's caller. Found by the libFuzzer `mcap` target in its first
/// minute. Fixed: the reader's length check requires the attachment's CRC.
#[test]
fn an_attachment_without_room_for_its_crc_is_refused() {
    let mut file = MCAP_MAGIC.to_vec();
    file.push(0x09); // Attachment: times 0, name "", media type "", no data, and no CRC
    file.extend(32u64.to_le_bytes());
    file.extend([0u8; 32]);
    let result = std::panic::catch_unwind(|| {
        capsule_record::SessionReader::new(std::io::Cursor::new(&file)).map(|_| ()).map_err(|e| e.to_string())
    });
    let e = result.expect("the reader panicked").unwrap_err();
    assert!(e.contains("attachment record"), "{e}");
    assert!(!targets::mcap(&file));
}

fn found(target: &str, name: &str) -> Vec<u8> {
    std::fs::read(capsule_fuzz::corpus::dir(target).join(name)).unwrap()
}

/// A 5 KB JPEG on which zune-jpeg (0.5.15, through `image`) panics in its AVX2 IDCT
/// (`called Option::unwrap() on a None value`): the panic reached the preprocessing pipeline's
/// caller. Found by the libFuzzer `frame` target in 30 s. Fixed: `capsule_vision::decode`
/// turns a decoder panic into a decode error.
#[test]
fn a_jpeg_the_decoder_panics_on_is_a_decode_error() {
    let input = found("frame", "found-jpeg-idct-panic");
    let jpeg = &input[5..];
    let result = std::panic::catch_unwind(|| capsule_vision::decode(jpeg).map(|_| ()));
    let e = result.expect("the decoder's panic reached the caller").unwrap_err();
    assert!(e.to_string().contains("decoder failed"), "{e}");
    assert!(!targets::frame(&input));
}

/// A magnetic pose whose axis is finite but so long that its norm overflows (1e200): the axis
/// "normalized" by an infinite norm is the zero vector, and `fit_position_axis` returned it as
/// a unit axis (so did `initial_guess` for a `Locate` request's guess). Found by the libFuzzer
/// `wire` target in about a minute. Fixed: an axis whose norm is not finite is refused.
#[test]
fn an_axis_whose_norm_overflows_is_refused() {
    let huge = capsule_proto::v1::Vector3 { x: 1e200, y: -1e200, z: 0.0 };
    let m = capsule_proto::v1::MagneticPose {
        position_m: Some(capsule_proto::v1::Vector3 { x: 0.0, y: 0.0, z: 0.05 }),
        axis: Some(huge),
        ..Default::default()
    };
    assert!(capsule_wire::magnetics::fit_position_axis(&m).is_none());
    let guess = capsule_magnetics::InitialGuess {
        position_m: Some(nalgebra::Vector3::new(0.0, 0.0, 0.05)),
        axis: Some(nalgebra::Vector3::new(1e200, 0.0, 1e200)),
        moment_am2: 0.1,
    };
    assert!(capsule_magnetics::track::initial_guess(&guess, 0.1).is_err());
    targets::wire(&found("wire", "found-magnetic-pose-huge-axis"));
}
