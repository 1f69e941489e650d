//! Writes a contact sheet PNG: `cargo run -p capsule-sim --example sheet -- out.png`.
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let out = std::env::args().nth(1).unwrap_or_else(|| "contact-sheet.png".into());
    let t = std::time::Instant::now();
    capsule_sim::contact_sheet(3, 0, 15, 2, &|| {})?.save(&out)?;
    eprintln!("{out} in {:?}", t.elapsed());
    Ok(())
}
