//! Fuzz harnesses for every decoder that takes bytes from outside the process: one function
//! per target taking arbitrary bytes, asserting what must hold for any input (no panic; a typed
//! error or a value that satisfies its invariants). The same functions run in two places:
//!
//! - in CI, from `tests/fuzz.rs`: proptest feeds each target a few hundred arbitrary inputs and
//!   mutations of valid encodings ([`seeds`]), under a counting allocator ([`alloc`]) that
//!   bounds what one input may allocate, and replays the committed corpus
//!   (`tests/data/fuzz/<target>/`, [`corpus`]);
//! - outside CI, from `fuzz/` (cargo-fuzz, libFuzzer, coverage-guided; not a workspace member):
//!   one libFuzzer target per function here, started from the same corpus.
//!
//! | target | decoder | input |
//! | --- | --- | --- |
//! | `wire` | prost decoding of the client messages and `capsule-wire`'s conversions, then the domain's validation (`TrackSession`, `PreprocessSettings`, `magnetic_fix`, `flow_to_planar`, `checked_pose`) | a selector byte, then a protobuf message |
//! | `frame` | a frame's checks and decoding (`frame_bytes`, then JPEG / PNG / raw through `decode_frame`) | encoding byte, width and height (u16 LE), then the frame's bytes |
//! | `mcap` | the session reader (`SessionReader`, MCAP), every frame it yields decoded as above | a session file |
//! | `tum` | TUM trajectory text (`read_tum_str`) | the file |
//! | `tokens` | the token file (`Tokens::parse`) and the `authorization` header (`Tokens::authorize`) | first line the header, the rest the file |

pub mod alloc;
pub mod corpus;
pub mod seeds;
pub mod targets;

/// A fuzz target: arbitrary bytes in, whether a valid value came out; a panic is a finding.
pub type Target = fn(&[u8]) -> bool;

/// The targets by name, as `tests/data/fuzz/<name>/` and `fuzz/fuzz_targets/<name>.rs` name them.
pub const TARGETS: [(&str, Target); 5] = [
    ("wire", targets::wire),
    ("frame", targets::frame),
    ("mcap", targets::mcap),
    ("tum", targets::tum),
    ("tokens", targets::tokens),
];

/// Dependencies whose panics the project's decoders catch and turn into errors (mcap 0.26 on
/// inconsistent chunk lengths, in `capsule-record`'s reader; zune-jpeg 0.5 on some corrupt
/// JPEGs, in `capsule_vision::decode`), by the path of their sources.
pub const GUARDED_PANICS: [&str; 2] = ["/mcap-", "/zune-jpeg-"];

/// For libFuzzer runs: libfuzzer-sys aborts on every panic, caught or not. This hook lets the
/// panics of [`GUARDED_PANICS`] unwind quietly to the catch that handles them; any other panic
/// is printed and aborts at once (and a guarded one that is not caught still aborts, at
/// libFuzzer's entry point).
pub fn install_libfuzzer_panic_hook() {
    let default_hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(move |info| {
        let guarded = info.location().is_some_and(|l| GUARDED_PANICS.iter().any(|g| l.file().contains(g)));
        if !guarded {
            default_hook(info);
            std::process::abort();
        }
    }));
}
