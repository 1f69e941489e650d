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
