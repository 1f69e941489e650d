//! `capsule token new`: a bearer token for a service started with `--auth-tokens`, and the line
//! that lists it in the token file (`capsule_service::auth`: the file holds the token's SHA-256,
//! never the token).

use std::io::Read as _;
use std::path::{Path, PathBuf};

use anyhow::{Context as _, bail};
use capsule_service::auth::{Scope, Tokens, token_hash_line};
use clap::{Args, Subcommand};

#[derive(Debug, Subcommand)]
pub enum TokenCommand {
    /// Make a random token (256 bits) for IDENTITY with SCOPES; write it to --out (mode 0600)
    /// and print the token-file line to add to the services' `--auth-tokens` file.
    New(NewArgs),
}

#[derive(Debug, Args)]
pub struct NewArgs {
    /// Who the token is for (letters, digits, '-', '_', '.', '@'; shown in logs and messages).
    #[arg(long)]
    identity: String,
    /// Comma-separated scopes: stream (sessions), read (info, models, reflection), train
    /// (train and publish models), admin (everything).
    #[arg(long, default_value = "stream,read")]
    scopes: String,
    /// File the token is written to (the client's `--token-file`); created, never overwritten.
    #[arg(long)]
    out: PathBuf,
    /// Also append the line to this token file (created if absent).
    #[arg(long)]
    append_to: Option<PathBuf>,
}

/// The token in `path`: its first line, trimmed.
pub fn read_token(path: &Path) -> anyhow::Result<String> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read the token file {}", path.display()))?;
    let token = text.lines().next().unwrap_or("").trim().to_string();
    if token.is_empty() {
        bail!("the token file {} is empty (make one with `capsule token new`)", path.display());
    }
    Ok(token)
}

fn random_hex(bytes: usize) -> anyhow::Result<String> {
    let mut buf = vec![0u8; bytes];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut buf))
        .context("cannot read /dev/urandom for a random token")?;
    Ok(buf.iter().map(|b| format!("{b:02x}")).collect())
}

pub fn run(command: TokenCommand) -> anyhow::Result<()> {
    match command {
        TokenCommand::New(args) => new(args),
    }
}

fn new(args: NewArgs) -> anyhow::Result<()> {
    for s in args.scopes.split(',') {
        if Scope::parse(s).is_none() {
            bail!("unknown scope {s:?}; scopes are {}", Scope::ALL.map(Scope::name).join(", "));
        }
    }
    let token = random_hex(32)?;
    let line = format!("{} {} {}", args.identity, args.scopes, token_hash_line(&token));
    // The line must parse as the services will parse it (identity rules included).
    Tokens::parse(&line).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create_new(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt as _;
        options.mode(0o600);
    }
    let mut file = options.open(&args.out).with_context(|| {
        format!("cannot create {} (an existing token file is never overwritten)", args.out.display())
    })?;
    std::io::Write::write_all(&mut file, format!("{token}\n").as_bytes())
        .with_context(|| format!("cannot write {}", args.out.display()))?;
    if let Some(list) = &args.append_to {
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .create(true)
            .open(list)
            .with_context(|| format!("cannot open {}", list.display()))?;
        std::io::Write::write_all(&mut f, format!("{line}\n").as_bytes())
            .with_context(|| format!("cannot append to {}", list.display()))?;
        eprintln!("appended {}'s line to {} (restart the services to load it)", args.identity, list.display());
    }
    eprintln!("token for {} written to {} (keep it secret); its token-file line:", args.identity, args.out.display());
    println!("{line}");
    Ok(())
}
