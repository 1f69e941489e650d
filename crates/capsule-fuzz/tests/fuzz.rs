//! The fuzz targets in CI: a few hundred arbitrary inputs and mutations of valid encodings per
//! target (flipped and set bytes, truncations, insertions, removals, repeated ranges, integer
//! and varint lengths inflated up to 2^64), each under the counting allocator with the target's
//! allocation budget; then the committed corpus, replayed.
#![allow(clippy::unwrap_used)]

use capsule_fuzz::alloc::{CountingAlloc, peak_bytes};
use capsule_fuzz::{TARGETS, corpus, seeds, targets};
use proptest::prelude::*;
use proptest::sample::Index;
use proptest::test_runner::Config;

#[global_allocator]
static ALLOC: CountingAlloc = CountingAlloc;

/// Runs one input through `target` under its allocation budget; whether it was accepted.
fn run(target: &str, data: &[u8]) -> bool {
    let f = TARGETS.iter().find(|(n, _)| *n == target).unwrap().1;
    let (accepted, peak) = peak_bytes(|| f(data));
    let budget = targets::allocation_budget(target, data.len());
    assert!(
        peak <= budget,
        "{target}: an input of {} bytes allocated {peak} bytes at once (budget {budget})",
        data.len()
    );
    accepted
}

#[derive(Debug, Clone)]
enum Mutation {
    Flip(Index, u8),
    Set(Index, u8),
    Truncate(Index),
    Insert(Index, Vec<u8>),
    Remove(Index, usize),
    Repeat(Index, usize, u8),
    /// A fixed-width integer overwritten with a large value (width 2, 4 or 8; either order).
    Inflate(Index, usize, usize, bool),
    /// A protobuf varint of a large value inserted (a length prefix, say).
    Varint(Index, usize),
}

const LARGE: [u64; 6] = [0xFFFF, 0x7FFF_FFFF, 0xFFFF_FFFF, 1 << 32, 1 << 40, u64::MAX];

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<Index>(), 0u8..8).prop_map(|(i, b)| Mutation::Flip(i, b)),
        (any::<Index>(), any::<u8>()).prop_map(|(i, v)| Mutation::Set(i, v)),
        any::<Index>().prop_map(Mutation::Truncate),
        (any::<Index>(), proptest::collection::vec(any::<u8>(), 1..16)).prop_map(|(i, b)| Mutation::Insert(i, b)),
        (any::<Index>(), 1usize..64).prop_map(|(i, n)| Mutation::Remove(i, n)),
        (any::<Index>(), 1usize..64, 1u8..8).prop_map(|(i, n, k)| Mutation::Repeat(i, n, k)),
        (any::<Index>(), prop_oneof![Just(2usize), Just(4), Just(8)], 0..LARGE.len(), any::<bool>())
            .prop_map(|(i, w, v, be)| Mutation::Inflate(i, w, v, be)),
        (any::<Index>(), 0..LARGE.len()).prop_map(|(i, v)| Mutation::Varint(i, v)),
    ]
}

fn varint(mut v: u64) -> Vec<u8> {
    let mut out = Vec::new();
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
    out
}

fn mutate(seed: &[u8], mutations: &[Mutation]) -> Vec<u8> {
    let mut b = seed.to_vec();
    for m in mutations {
        let at = |i: &Index, len: usize| if len == 0 { 0 } else { i.index(len) };
        match m {
            Mutation::Flip(i, bit) if !b.is_empty() => {
                let k = at(i, b.len());
                b[k] ^= 1 << bit;
            }
            Mutation::Set(i, v) if !b.is_empty() => {
                let k = at(i, b.len());
                b[k] = *v;
            }
            Mutation::Truncate(i) => b.truncate(at(i, b.len() + 1)),
            Mutation::Insert(i, bytes) => {
                let k = at(i, b.len() + 1);
                b.splice(k..k, bytes.iter().copied());
            }
            Mutation::Remove(i, n) if !b.is_empty() => {
                let k = at(i, b.len());
                b.drain(k..(k + n).min(b.len()));
            }
            Mutation::Repeat(i, n, times) if !b.is_empty() => {
                let k = at(i, b.len());
                let chunk: Vec<u8> = b[k..(k + n).min(b.len())].to_vec();
                for _ in 0..*times {
                    b.splice(k..k, chunk.iter().copied());
                }
            }
            Mutation::Inflate(i, width, v, be) if b.len() >= *width => {
                let k = at(i, b.len() - width + 1);
                let value = LARGE[*v];
                let bytes = if *be { value.to_be_bytes() } else { value.to_le_bytes() };
                let bytes = if *be { &bytes[8 - width..] } else { &bytes[..*width] };
                b[k..k + width].copy_from_slice(bytes);
            }
            Mutation::Varint(i, v) => {
                let k = at(i, b.len() + 1);
                b.splice(k..k, varint(LARGE[*v]));
            }
            _ => {}
        }
    }
    b
}

fn seeds_of(target: &str) -> Vec<Vec<u8>> {
    seeds::all().into_iter().filter(|(t, _, _)| *t == target).map(|(_, _, b)| b).collect()
}

fn config(cases: u32) -> Config {
    Config { cases, failure_persistence: None, ..Config::default() }
}

macro_rules! fuzz_target_tests {
    ($target:literal, $arbitrary:ident, $mutated:ident, $cases:expr) => {
        proptest! {
            #![proptest_config(config($cases))]

            #[test]
            fn $arbitrary(data in proptest::collection::vec(any::<u8>(), 0..2048)) {
                run($target, &data);
            }

            #[test]
            fn $mutated(seed in any::<Index>(), mutations in proptest::collection::vec(mutation(), 1..8)) {
                let all = seeds_of($target);
                let data = mutate(&all[seed.index(all.len())], &mutations);
                run($target, &data);
            }
        }
    };
}

fuzz_target_tests!("wire", wire_arbitrary_bytes, wire_mutated_messages, 300);
fuzz_target_tests!("frame", frame_arbitrary_bytes, frame_mutated_images, 300);
fuzz_target_tests!("mcap", mcap_arbitrary_bytes, mcap_mutated_sessions, 300);
fuzz_target_tests!("tum", tum_arbitrary_bytes, tum_mutated_files, 300);
fuzz_target_tests!("tokens", tokens_arbitrary_bytes, tokens_mutated_files, 300);

proptest! {
    #![proptest_config(config(300))]

    #[test]
    fn tum_arbitrary_text(text in "[0-9 .,eE+\\-#\n\tnaifNI]{0,600}") {
        run("tum", text.as_bytes());
    }

    #[test]
    fn tokens_arbitrary_text(text in "(Bearer |bearer )?[a-z0-9 ,:#\n\t_@.+\\-]{0,300}(sha256:[0-9a-fA-F+\\- ]{60,70})?[a-z ,\n]{0,40}") {
        run("tokens", text.as_bytes());
    }
}

#[test]
fn every_seed_is_accepted() {
    for (target, name, bytes) in seeds::all() {
        assert!(run(target, &bytes), "{target} seed {name} is refused");
    }
}

#[test]
fn the_committed_corpus_replays() {
    let mut total = 0usize;
    for (target, _) in TARGETS {
        let files = corpus::files(target).unwrap_or_else(|e| panic!("{}: {e}", corpus::dir(target).display()));
        assert!(files.iter().any(|(n, _)| n.starts_with("seed-")), "{target}: the corpus has no seed");
        for (name, bytes) in files {
            assert!(bytes.len() <= 64 << 10, "{target}/{name} has {} bytes; keep corpus files small", bytes.len());
            total += bytes.len();
            eprintln!("{target}/{name}: accepted {}", run(target, &bytes));
        }
    }
    assert!(total < 1 << 20, "the corpus holds {total} bytes; keep it under 1 MB");
}

/// Rewrites `tests/data/fuzz/<target>/seed-*` from [`seeds::all`]:
/// `cargo test -p capsule-fuzz --test fuzz -- --ignored write_seed_corpus`.
#[test]
#[ignore = "writes the committed corpus"]
fn write_seed_corpus() {
    for (target, name, bytes) in seeds::all() {
        if bytes.len() > 16 << 10 {
            continue; // the recorder's own session: 160 KB of schemas (the compact ones stand in)
        }
        let dir = corpus::dir(target);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join(format!("seed-{name}")), bytes).unwrap();
    }
}
