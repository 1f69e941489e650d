//! Hot model swap: bundles published into the registry directory while fusion serves are found
//! and served to new sessions, sessions already running keep the model they started with,
//! incomplete and corrupt bundles are refused with their reason, `Fusion.ReloadModels` rescans
//! at once and needs the admin scope. The chain runs in-process on loopback; waits are on
//! predicates (GetInfo answering the new set), never fixed sleeps.
#![allow(clippy::unwrap_used)]

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use capsule_fusion_service::library::Scanner;
use capsule_model::{BundleMeta, NetConfig, Normalization, Variant, Weights};
use capsule_proto::v1;
use common::*;
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Code;

/// 2027-01-15, the creation time of the first test bundle; later ones are a day apart, so the
/// newest is the last made.
const FIRST_CREATED_NS: u64 = 1_800_000_000_000_000_000;
const DAY_NS: u64 = 86_400_000_000_000;

/// A random-weights fusion bundle published (atomically, as the trainer does) into `dir`,
/// created `day` days after the first; its version and directory.
fn publish(dir: &Path, seed: u64, day: u64) -> (String, PathBuf) {
    let weights = Weights::random(NetConfig::default_for(Variant::Fusion), Normalization::default(), seed).unwrap();
    let meta = BundleMeta { created_unix_ns: Some(FIRST_CREATED_NS + day * DAY_NS), ..Default::default() };
    let info = capsule_model::write_bundle(dir, &weights, meta).unwrap();
    (info.version, info.dir)
}

/// Copies the files of bundle `from` into `to` (created), as an operator's `cp -r` would;
/// with `cut`, the graph `fusion.onnx` is copied only up to that many bytes.
fn copy_bundle(from: &Path, to: &Path, cut: Option<usize>) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let mut bytes = std::fs::read(entry.path()).unwrap();
        if entry.file_name() == "fusion.onnx"
            && let Some(cut) = cut
        {
            bytes.truncate(cut);
        }
        std::fs::write(to.join(entry.file_name()), bytes).unwrap();
    }
}

/// The chain with fusion loading its models itself from `models` (default `newest`, batches
/// of one so that loading a bundle is quick), scanning it every `poll_ms`.
async fn chain_on(models: &Path, poll_ms: u64, adjust: impl FnOnce(&mut ChainConfig)) -> Chain {
    let models = models.to_path_buf();
    start_chain_loading(
        move |c| {
            c.fusion.models_dir = models;
            c.fusion.models_poll_ms = poll_ms;
            c.fusion.max_batch = 1;
            adjust(c);
        },
        true,
    )
    .await
}

async fn info(chain: &mut Chain) -> v1::FusionInfo {
    chain.client.get_info(v1::GetInfoRequest {}).await.unwrap().into_inner()
}

/// Asks GetInfo until `done` holds (the periodic scan has run), for at most 20 s.
async fn until_info(chain: &mut Chain, what: &str, done: impl Fn(&v1::FusionInfo) -> bool) -> v1::FusionInfo {
    let deadline = Instant::now() + Duration::from_secs(20);
    loop {
        let info = info(chain).await;
        if done(&info) {
            return info;
        }
        assert!(Instant::now() < deadline, "{what}: still {info:?}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// A session streamed through a channel, sending as the test goes.
struct Live {
    tx: mpsc::Sender<v1::SessionInput>,
    stream: tonic::Streaming<v1::PoseEstimate>,
    /// Frames sent so far.
    sent: u64,
}

async fn open(chain: &mut Chain, start: v1::SessionStart) -> Live {
    let (tx, rx) = mpsc::channel(8);
    tx.send(start_input(start)).await.unwrap();
    let stream = chain.client.localize(ReceiverStream::new(rx)).await.unwrap().into_inner();
    Live { tx, stream, sent: 0 }
}

impl Live {
    /// Sends `frames` more frames with their samples and returns the estimates with a pose
    /// that came for them (at least one).
    async fn advance(&mut self, s: &Synthetic, frames: u64) -> Vec<v1::PoseEstimate> {
        let (from, to) = (self.sent, self.sent + frames);
        for m in s.inputs(to).into_iter().skip_while(|m| match &m.input {
            Some(v1::session_input::Input::Frame(f)) => f.sequence < from,
            Some(v1::session_input::Input::HallSample(h)) => from > 0 && h.timestamp_ns <= s.frame_time_ns(from - 1),
            _ => true,
        }) {
            self.tx.send(m).await.unwrap();
        }
        self.sent = to;
        let mut out = Vec::new();
        // Keyframes come every few frames: wait for one from this stretch.
        while out.is_empty() {
            let e = self.stream.message().await.unwrap().expect("the session ended early");
            if e.error.is_none() && e.sequence >= from {
                out.push(e);
            }
        }
        out
    }

    async fn end(mut self) -> Vec<v1::PoseEstimate> {
        self.tx.send(end_input()).await.unwrap();
        collect(&mut self.stream).await.unwrap()
    }
}

fn versions_of(estimates: &[v1::PoseEstimate]) -> Vec<&str> {
    let mut v: Vec<&str> = estimates.iter().filter(|e| e.error.is_none()).map(|e| e.model_version.as_str()).collect();
    v.dedup();
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_bundle_copied_in_while_serving_goes_to_new_sessions_and_running_ones_keep_theirs() {
    let registry = scratch("swap-registry");
    let staging = scratch("swap-staging");
    let (old, _) = publish(&registry, 31, 0);
    let mut chain = chain_on(&registry, 25, |_| {}).await;
    let before = info(&mut chain).await;
    assert!(before.model_versions.contains(&old), "{before:?}");
    assert_eq!(before.default_model_version, old);

    // A session naming no model gets the newest bundle: the old one.
    let s = Synthetic::default();
    let mut on_old = open(&mut chain, s.start("on-old")).await;
    let first = on_old.advance(&s, 10).await;
    assert_eq!(versions_of(&first), [old.as_str()]);

    // An operator copies a newer bundle in while fusion serves: it is found, loaded, listed,
    // and becomes the default (`newest`).
    let (new, made) = publish(&staging, 32, 1);
    copy_bundle(&made, &registry.join(&new), None);
    let after = until_info(&mut chain, "the copied bundle listed", |i| i.model_versions.contains(&new)).await;
    assert_eq!(after.default_model_version, new, "{after:?}");
    assert!(after.model_versions.contains(&old) && after.model_versions.contains(&format!("{new}+ekf")));

    // The next session gets the new version; the running one keeps the old.
    let mut on_new = open(&mut chain, s.start("on-new")).await;
    assert_eq!(versions_of(&on_new.advance(&s, 10).await), [new.as_str()]);
    assert_eq!(versions_of(&on_old.advance(&s, 10).await), [old.as_str()]);
    // A session may still ask for the old version by name.
    let mut named = s.start("named-old");
    named.model_version = old.clone();
    let mut named = open(&mut chain, named).await;
    assert_eq!(versions_of(&named.advance(&s, 10).await), [old.as_str()]);

    // The new bundle's directory is removed: it is no longer offered to new sessions (the
    // default goes back to the old one), and the session running on it goes on with it.
    std::fs::remove_dir_all(registry.join(&new)).unwrap();
    let removed = until_info(&mut chain, "the removed bundle gone", |i| !i.model_versions.contains(&new)).await;
    assert_eq!(removed.default_model_version, old, "{removed:?}");
    assert_eq!(versions_of(&on_new.advance(&s, 10).await), [new.as_str()]);
    let mut wanted = s.start("wants-removed");
    wanted.model_version = new.clone();
    let status = localize_error(&mut chain.client, vec![start_input(wanted), end_input()]).await;
    assert_eq!(status.code(), Code::InvalidArgument, "{status:?}");
    assert!(status.message().contains("unknown model version"), "{status:?}");

    // Every estimate of each session carried the version it started with.
    assert!(versions_of(&on_old.end().await).iter().all(|v| *v == old));
    assert!(versions_of(&on_new.end().await).iter().all(|v| *v == new));
    assert!(versions_of(&named.end().await).iter().all(|v| *v == old));
    let text = metrics_text(&chain.fusion).await;
    // (A scan may have caught the copy half done and refused it once before it completed:
    // failures are tested below, with no periodic scan.)
    assert_eq!(metric(&text, "fusion_model_loads_total{outcome=\"loaded\"}"), 2.0);
    assert_eq!(metric(&text, "fusion_models_served"), 1.0);
    chain.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn half_written_and_corrupt_bundles_are_refused_with_their_reason_and_fusion_keeps_serving() {
    let registry = scratch("refuse-registry");
    let staging = scratch("refuse-staging");
    let (old, _) = publish(&registry, 41, 0);
    // Only ReloadModels scans (no periodic scan): each step below is deterministic.
    let mut chain = chain_on(&registry, 0, |_| {}).await;
    let (new, made) = publish(&staging, 42, 1);
    let graph_len = std::fs::metadata(made.join("fusion.onnx")).unwrap().len() as usize;

    // A copy that stopped half way: refused, naming the file and its size.
    copy_bundle(&made, &registry.join("half"), Some(graph_len / 2));
    // A complete copy whose graph has a flipped byte: refused by its sha256.
    copy_bundle(&made, &registry.join("corrupt"), None);
    let graph = registry.join("corrupt").join("fusion.onnx");
    let mut bytes = std::fs::read(&graph).unwrap();
    bytes[graph_len / 3] ^= 0x5a;
    std::fs::write(&graph, bytes).unwrap();
    // A directory without a manifest.
    std::fs::create_dir_all(registry.join("empty")).unwrap();

    let reply = chain.client.reload_models(v1::ReloadModelsRequest {}).await.unwrap().into_inner();
    assert!(reply.loaded.is_empty(), "{reply:?}");
    let reason =
        |bundle: &str| reply.failed.iter().find(|p| p.bundle == bundle).map(|p| p.reason.clone()).unwrap_or_default();
    assert!(reason("half").contains(&format!("bytes, the manifest says {graph_len}")), "{reply:?}");
    assert!(reason("corrupt").contains("sha256"), "{reply:?}");
    assert!(reason("empty").contains("manifest.json"), "{reply:?}");
    assert!(!reply.model_versions.contains(&new), "{reply:?}");
    assert_eq!(reply.default_model_version, old);
    let text = metrics_text(&chain.fusion).await;
    assert_eq!(metric(&text, "fusion_model_loads_total{outcome=\"failed\"}"), 3.0);

    // The service keeps serving the old model.
    let s = Synthetic::default();
    let mut session = open(&mut chain, s.start("still-serving")).await;
    assert_eq!(versions_of(&session.advance(&s, 10).await), [old.as_str()]);

    // Unchanged, they are listed again and not retried (not counted again).
    let again = chain.client.reload_models(v1::ReloadModelsRequest {}).await.unwrap().into_inner();
    assert_eq!(again.failed.len(), 3, "{again:?}");
    let text = metrics_text(&chain.fusion).await;
    assert_eq!(metric(&text, "fusion_model_loads_total{outcome=\"failed\"}"), 3.0);

    // The copy completes: its files changed, so it is tried again, loaded and served.
    copy_bundle(&made, &registry.join("half"), None);
    let done = chain.client.reload_models(v1::ReloadModelsRequest {}).await.unwrap().into_inner();
    assert_eq!(done.loaded, vec![new.clone()], "{done:?}");
    assert_eq!(done.default_model_version, new);
    assert_eq!(done.failed.len(), 2, "the corrupt one stays refused: {done:?}");
    assert_eq!(info(&mut chain).await.default_model_version, new);
    assert_eq!(versions_of(&session.advance(&s, 10).await), [old.as_str()]);
    session.end().await;
    chain.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reloading_models_needs_the_admin_scope() {
    use capsule_service::auth::token_hash_line;
    let registry = scratch("admin-registry");
    publish(&registry, 51, 0);
    let tokens = scratch("admin-tokens").join("tokens");
    let lines = format!("ward-1 stream,read {}\nops admin {}\n", token_hash_line("ward"), token_hash_line("ops"));
    std::fs::write(&tokens, lines).unwrap();
    let mut chain = chain_on(&registry, 0, |c| c.fusion.server.auth_tokens = Some(tokens.clone())).await;
    let call = |token: Option<&str>| {
        let mut request = tonic::Request::new(v1::ReloadModelsRequest {});
        if let Some(t) = token {
            request.metadata_mut().insert("authorization", format!("Bearer {t}").parse().unwrap());
        }
        request
    };
    let status = chain.client.reload_models(call(None)).await.unwrap_err();
    assert_eq!(status.code(), Code::Unauthenticated, "{status:?}");
    let status = chain.client.reload_models(call(Some("ward"))).await.unwrap_err();
    assert_eq!(status.code(), Code::PermissionDenied, "{status:?}");
    assert!(status.message().contains("admin"), "{status:?}");
    let reply = chain.client.reload_models(call(Some("ops"))).await.unwrap().into_inner();
    assert!(reply.failed.is_empty() && reply.loaded.is_empty(), "nothing new: {reply:?}");
    chain.stop().await;
}

/// The scanner on its own: a copy still being written is pending (not refused) while it
/// changes and refused once it stops changing incomplete; at most `max_models` bundles are
/// loaded (the newest), the others stand by and come back when a newer one goes; a fixed
/// default bundle is always kept.
#[test]
fn the_scanner_waits_for_copies_to_settle_and_bounds_what_it_loads() {
    let registry = scratch("scanner-registry");
    let staging = scratch("scanner-staging");
    let (a, _) = publish(&registry, 61, 0);
    let (b, _) = publish(&registry, 62, 1);
    let mut scanner = Scanner::new(&registry, 1, 1, "newest");
    let first = scanner.scan(false).unwrap();
    assert_eq!(first.loaded, vec![b.clone()], "only the newest: {first:?}");
    assert_eq!(first.standby.len(), 1, "{first:?}");
    assert!(first.standby[0].1.contains("--max-models"), "{first:?}");

    // A copy under way: pending while its files change, refused when they stop, loaded when
    // it completes.
    let (c, made) = publish(&staging, 63, 2);
    let copy = registry.join("copy");
    std::fs::create_dir_all(&copy).unwrap();
    std::fs::copy(made.join("manifest.json"), copy.join("manifest.json")).unwrap();
    let pending = scanner.scan(true).unwrap();
    assert_eq!(pending.pending.len(), 1, "{pending:?}");
    assert!(pending.failed.is_empty() && pending.newly_failed == 0, "{pending:?}");
    let stalled = scanner.scan(true).unwrap();
    assert_eq!((stalled.failed.len(), stalled.newly_failed), (1, 1), "{stalled:?}");
    assert!(stalled.failed[0].1.contains("fusion.onnx"), "{stalled:?}");
    copy_bundle(&made, &copy, None);
    let loaded = scanner.scan(true).unwrap();
    assert_eq!(loaded.loaded, vec![c.clone()], "{loaded:?}");
    assert_eq!(loaded.unloaded.iter().map(|(v, _)| v.as_str()).collect::<Vec<_>>(), [b.as_str()], "evicted");
    let served: Vec<String> = scanner.models().iter().map(|m| m.version().to_string()).collect();
    assert_eq!(served, vec![c.clone()]);

    // The newest goes: the one standing by is loaded again.
    std::fs::remove_dir_all(&copy).unwrap();
    let back = scanner.scan(true).unwrap();
    assert_eq!(back.loaded, vec![b.clone()], "{back:?}");
    assert_eq!(back.unloaded.iter().map(|(v, _)| v.as_str()).collect::<Vec<_>>(), [c.as_str()]);

    // A fixed default is kept beyond the limit and after its directory goes.
    let mut pinned = Scanner::new(&registry, 1, 1, &format!("{a}+ekf"));
    pinned.scan(false).unwrap();
    let mut served: Vec<String> = pinned.models().iter().map(|m| m.version().to_string()).collect();
    served.sort();
    assert_eq!(served, vec![a.clone(), b.clone()]);
    let a_dir = registry.join(&a);
    std::fs::remove_dir_all(&a_dir).unwrap();
    let report = pinned.scan(true).unwrap();
    assert!(report.unloaded.is_empty(), "{report:?}");
    assert!(pinned.models().iter().any(|m| m.version() == a));
}
