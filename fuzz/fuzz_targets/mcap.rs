//! libFuzzer over `capsule_fuzz::targets::mcap` (see that crate for the input format).
#![no_main]

libfuzzer_sys::fuzz_target!(
    init: capsule_fuzz::install_libfuzzer_panic_hook(),
    |data: &[u8]| {
        capsule_fuzz::targets::mcap(data);
    }
);
