//! `capsule sessions`: the session store, from a running fusion service (`capsule.v1.Sessions`,
//! with its tokens and TLS; every call audited there), or from the store's database itself
//! with `--db` (an operator on the host; audited as `local:<user>`).

use std::io::Write as _;
use std::path::PathBuf;

use anyhow::{Context as _, bail};
use capsule_fusion_service::catalog::{source_name, status_name, status_to_wire};
use capsule_proto::v1;
use capsule_proto::v1::sessions_client::SessionsClient;
use capsule_store::{AuditEntry, Filter, Store};
use clap::{Args, Subcommand, ValueEnum};
use tonic::transport::Channel;

#[derive(Debug, Args)]
pub struct Connection {
    /// URL of the fusion service serving `capsule.v1.Sessions`.
    #[arg(long, env = "CAPSULE_SERVER", default_value = "http://127.0.0.1:50051", global = true)]
    server: String,
    /// Read the store's database directly instead (`sqlite://recordings/sessions.db`, the
    /// demo's and `capsule serve`'s default, or `postgres://...`).
    #[arg(long, env = "CAPSULE_STORE_URL", global = true)]
    db: Option<String>,
    /// File holding the bearer token (first line), for a service started with `--auth-tokens`.
    #[arg(long, env = "CAPSULE_TOKEN_FILE", global = true)]
    token_file: Option<PathBuf>,
    /// CA certificate (PEM) of an `https://` server.
    #[arg(long, env = "CAPSULE_CA", global = true)]
    ca: Option<PathBuf>,
    /// Client certificate and key (PEM) for mutual TLS.
    #[arg(long, env = "CAPSULE_CLIENT_CERT", requires = "key", global = true)]
    cert: Option<PathBuf>,
    #[arg(long, env = "CAPSULE_CLIENT_KEY", requires = "cert", global = true)]
    key: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct SessionsArgs {
    #[command(flatten)]
    connection: Connection,
    #[command(subcommand)]
    command: SessionsCommand,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum StatusArg {
    Running,
    Completed,
    Cancelled,
    Failed,
    Interrupted,
}

impl StatusArg {
    fn store(self) -> capsule_store::Status {
        match self {
            StatusArg::Running => capsule_store::Status::Running,
            StatusArg::Completed => capsule_store::Status::Completed,
            StatusArg::Cancelled => capsule_store::Status::Cancelled,
            StatusArg::Failed => capsule_store::Status::Failed,
            StatusArg::Interrupted => capsule_store::Status::Interrupted,
        }
    }
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum FormatArg {
    Tum,
    Csv,
    Fhir,
    Mcap,
}

#[derive(Debug, Subcommand)]
enum SessionsCommand {
    /// Sessions, newest first, one per line.
    List {
        #[arg(long)]
        patient: Option<String>,
        #[arg(long)]
        procedure: Option<String>,
        #[arg(long, value_enum)]
        status: Option<StatusArg>,
        #[arg(long)]
        model: Option<String>,
        /// At most this many (0: 100).
        #[arg(long, default_value_t = 0)]
        limit: u32,
    },
    /// One session: its row and a summary of its trajectory.
    Show { uid: String },
    /// Export a session (to stdout unless --out).
    Export {
        uid: String,
        #[arg(long, value_enum, default_value = "tum")]
        format: FormatArg,
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Follow a running session's estimates (one line each) until it ends.
    Watch { uid: String },
    /// Delete an ended session with its recording (admin).
    Delete { uid: String },
    /// The audit trail (admin).
    Audit {
        #[arg(long)]
        identity: Option<String>,
        #[arg(long)]
        uid: Option<String>,
        #[arg(long, default_value_t = 0)]
        limit: u32,
    },
}

fn time(ns: u64) -> String {
    if ns == 0 { "-".into() } else { capsule_store::export::iso8601(i64::try_from(ns).unwrap_or(i64::MAX)) }
}

fn print_summary(s: &v1::SessionSummary) {
    println!(
        "{}  {:<24} {:<10} {:<16} started {} ended {}  {} keyframes{}",
        s.uid,
        s.session_id,
        status_name(s.status),
        s.model_version,
        time(s.started_unix_ns),
        time(s.ended_unix_ns),
        s.keyframes,
        if s.recorded { "  recorded" } else { "" }
    );
}

fn estimate_line(e: &v1::PoseEstimate) -> String {
    let p = e.pose.as_ref().and_then(|p| p.position_m).unwrap_or_default();
    let source = source_name(e.source);
    format!(
        "{:>6} t={:.3}s  x={:+.2} y={:+.2} z={:+.2} mm  {source}{}",
        e.sequence,
        e.timestamp_ns as f64 * 1e-9,
        p.x * 1e3,
        p.y * 1e3,
        p.z * 1e3,
        if e.keyframe { "  keyframe" } else { "" }
    )
}

pub fn run(args: SessionsArgs, runtime: &tokio::runtime::Runtime) -> anyhow::Result<()> {
    runtime.block_on(async move {
        match &args.connection.db {
            Some(url) => local(url, args.command).await,
            None => remote(&args.connection, args.command).await,
        }
    })
}

fn request<T>(message: T, token: Option<&str>) -> anyhow::Result<tonic::Request<T>> {
    let mut r = tonic::Request::new(message);
    if let Some(t) = token {
        r.metadata_mut().insert("authorization", capsule_cluster::client::bearer(t)?);
    }
    Ok(r)
}

async fn remote(c: &Connection, command: SessionsCommand) -> anyhow::Result<()> {
    let tls =
        capsule_service::tls::ClientTls { ca: c.ca.clone(), cert: c.cert.clone(), key: c.key.clone(), domain: None };
    let channel = capsule_cluster::client::connect_with(&c.server, &tls).await?;
    let mut client: SessionsClient<Channel> =
        SessionsClient::new(channel).max_decoding_message_size(capsule_service::DEFAULT_MAX_MESSAGE_BYTES);
    let token = c.token_file.as_deref().map(crate::token::read_token).transpose()?;
    let token = token.as_deref();
    match command {
        SessionsCommand::List { patient, procedure, status, model, limit } => {
            let status = status.map_or(0, |s| status_to_wire(s.store()) as i32);
            let r = v1::ListSessionsRequest {
                patient_id: patient.unwrap_or_default(),
                procedure_id: procedure.unwrap_or_default(),
                status,
                model_version: model.unwrap_or_default(),
                limit,
                ..Default::default()
            };
            let list = client.list_sessions(request(r, token)?).await?.into_inner().sessions;
            if list.is_empty() {
                eprintln!("no sessions match");
            }
            list.iter().for_each(print_summary);
        }
        SessionsCommand::Show { uid } => {
            let d = client
                .get_session(request(v1::GetSessionRequest { uid, summary_only: false }, token)?)
                .await?
                .into_inner();
            let s = d.session.context("the service sent no session")?;
            print_summary(&s);
            if !s.status_message.is_empty() {
                println!("  ended: {}", s.status_message);
            }
            println!(
                "  camera {}; replica {}; streamed by {}",
                s.camera,
                s.replica,
                if s.identity.is_empty() { "-" } else { &s.identity }
            );
            println!("  {} estimates", d.estimates.len());
            if let (Some(a), Some(b)) = (d.estimates.first(), d.estimates.last()) {
                println!("  first {}", estimate_line(a));
                println!("  last  {}", estimate_line(b));
            }
        }
        SessionsCommand::Export { uid, format, out } => {
            let format = match format {
                FormatArg::Tum => v1::ExportFormat::Tum,
                FormatArg::Csv => v1::ExportFormat::Csv,
                FormatArg::Fhir => v1::ExportFormat::Fhir,
                FormatArg::Mcap => v1::ExportFormat::Mcap,
            };
            let mut stream = client
                .export_session(request(v1::ExportSessionRequest { uid, format: format as i32 }, token)?)
                .await?
                .into_inner();
            let mut data = Vec::new();
            while let Some(chunk) = stream.message().await? {
                data.extend_from_slice(&chunk.data);
            }
            write_out(out, &data)?;
        }
        SessionsCommand::Watch { uid } => {
            let mut stream = client.watch_session(request(v1::WatchSessionRequest { uid }, token)?).await?.into_inner();
            while let Some(e) = stream.message().await? {
                println!("{}", estimate_line(&e));
            }
        }
        SessionsCommand::Delete { uid } => {
            let r = client
                .delete_session(request(v1::DeleteSessionRequest { uid: uid.clone() }, token)?)
                .await?
                .into_inner();
            println!("deleted {uid}{}", if r.recording_deleted { " and its recording" } else { "" });
        }
        SessionsCommand::Audit { identity, uid, limit } => {
            let r = v1::ListAuditRequest {
                identity: identity.unwrap_or_default(),
                uid: uid.unwrap_or_default(),
                limit,
                ..Default::default()
            };
            for a in client.list_audit(request(r, token)?).await?.into_inner().records {
                println!("{}  {:<20} {:<14} {}  {}", time(a.at_unix_ns), a.identity, a.action, a.uid, a.detail);
            }
        }
    }
    Ok(())
}

fn write_out(out: Option<PathBuf>, data: &[u8]) -> anyhow::Result<()> {
    match out {
        Some(path) => {
            std::fs::write(&path, data).with_context(|| format!("writing {}", path.display()))?;
            eprintln!("wrote {} ({} bytes)", path.display(), data.len());
        }
        None => std::io::stdout().write_all(data)?,
    }
    Ok(())
}

/// The same commands on the database itself (no service), audited as `local:<user>`.
async fn local(url: &str, command: SessionsCommand) -> anyhow::Result<()> {
    let store = Store::open(url).await?;
    let who = format!("local:{}", std::env::var("USER").unwrap_or_else(|_| "unknown".into()));
    let audit = |action: &str, target: &str| AuditEntry {
        at_ns: capsule_store::now_ns(),
        identity: who.clone(),
        action: action.into(),
        target: target.into(),
        detail: "capsule sessions --db".into(),
    };
    let session = |uid: &str| {
        let store = store.clone();
        let uid = uid.to_string();
        async move { store.get(&uid).await?.with_context(|| format!("no session with uid {uid:?} in the store")) }
    };
    match command {
        SessionsCommand::List { patient, procedure, status, model, limit } => {
            store.audit(&audit("list", "")).await?;
            let filter = Filter {
                patient_id: patient,
                procedure_id: procedure,
                status: status.map(StatusArg::store),
                model_version: model,
                limit,
                ..Filter::default()
            };
            let list = store.list(&filter).await?;
            if list.is_empty() {
                eprintln!("no sessions match");
            }
            for s in list {
                println!(
                    "{}  {:<24} {:<10} {:<16} started {} ended {}  {} keyframes{}",
                    s.uid,
                    s.session_id,
                    s.status,
                    s.model_version,
                    capsule_store::export::iso8601(s.started_ns),
                    s.ended_ns.map_or_else(|| "-".into(), capsule_store::export::iso8601),
                    s.keyframes,
                    if s.recording.is_some() { "  recorded" } else { "" }
                );
            }
        }
        SessionsCommand::Show { uid } => {
            let s = session(&uid).await?;
            store.audit(&audit("get", &uid)).await?;
            let t = store.trajectory(&uid).await?;
            let sum = capsule_store::export::summary(&t);
            println!("{}  {}  {}  {}", s.uid, s.session_id, s.status, s.model_version);
            println!(
                "  {} estimates, {} keyframes, path {:.1} mm over {:.1} s, {:.0} % fused",
                t.len(),
                sum.keyframes,
                sum.path_length_m * 1e3,
                sum.duration_s,
                sum.fused_share * 100.0
            );
            if let Some(r) = &s.recording {
                println!("  recording {r}");
            }
        }
        SessionsCommand::Export { uid, format, out } => {
            let s = session(&uid).await?;
            let name = match format {
                FormatArg::Tum => "tum",
                FormatArg::Csv => "csv",
                FormatArg::Fhir => "fhir",
                FormatArg::Mcap => "mcap",
            };
            store.audit(&audit(&format!("export:{name}"), &uid)).await?;
            let t = store.trajectory(&uid).await?;
            let data = match format {
                FormatArg::Tum => capsule_store::export::tum(&t).into_bytes(),
                FormatArg::Csv => capsule_store::export::csv(&t).into_bytes(),
                FormatArg::Fhir => serde_json::to_vec_pretty(&capsule_store::export::fhir_bundle(
                    &s,
                    &t,
                    &capsule_store::export::FhirSystems::default(),
                ))?,
                FormatArg::Mcap => {
                    let path = s.recording.as_deref().context("the session was not recorded")?;
                    std::fs::read(path).with_context(|| format!("reading {path}"))?
                }
            };
            write_out(out, &data)?;
        }
        SessionsCommand::Watch { .. } => bail!("watch follows a running session: ask the service (leave out --db)"),
        SessionsCommand::Delete { .. } => {
            bail!("delete goes through the service (leave out --db), which also removes the recording")
        }
        SessionsCommand::Audit { identity, uid, limit } => {
            store.audit(&audit("audit", uid.as_deref().unwrap_or(""))).await?;
            for a in store.audit_log(0, identity.as_deref(), uid.as_deref(), limit).await? {
                println!(
                    "{}  {:<20} {:<14} {}  {}",
                    capsule_store::export::iso8601(a.at_ns),
                    a.identity,
                    a.action,
                    a.target,
                    a.detail
                );
            }
        }
    }
    Ok(())
}
