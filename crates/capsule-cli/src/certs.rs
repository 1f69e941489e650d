//! `capsule certs`: a development PKI (`capsule_service::tls::dev_pki`) so that a newcomer can
//! run the cluster secured in one command: `capsule certs --out certs && capsule serve all
//! --tls-dir certs`.

use std::path::PathBuf;

use anyhow::anyhow;
use clap::Args;

#[derive(Debug, Args)]
pub struct CertsArgs {
    /// Directory to create the files in (never overwritten): ca.pem, ca.key, server.pem,
    /// server.key, client.pem, client.key.
    #[arg(long)]
    out: PathBuf,
    /// Host names and addresses the server certificate is valid for (repeat the flag).
    #[arg(long = "host", default_values_t = ["localhost".to_string(), "127.0.0.1".to_string(), "::1".to_string()])]
    hosts: Vec<String>,
    /// Common name of the client certificate.
    #[arg(long, default_value = "capsule-client")]
    client_name: String,
}

pub fn run(args: CertsArgs) -> anyhow::Result<()> {
    let pki = capsule_service::tls::dev_pki(&args.hosts, &args.client_name).map_err(|e| anyhow!(e))?;
    let files = pki.write(&args.out).map_err(|e| anyhow!(e))?;
    for f in &files {
        println!("{}", f.display());
    }
    eprintln!(
        "development certificates for {} (valid {} days; keep the .key files private). Serve with \
         `capsule serve all --tls-dir {}`, connect with `capsule stream --server https://127.0.0.1:50051 --ca {}/ca.pem ...`",
        args.hosts.join(", "),
        capsule_service::tls::DEV_CERT_DAYS,
        args.out.display(),
        args.out.display()
    );
    Ok(())
}
