//! Issue 19 through the whole chain: a session lands in the fusion service's session store,
//! and its TUM export, read and compared as `capsule traj ape` does (capsule-geometry's
//! `read_tum_str`, `associate`, `absolute_errors`), gives the ATE the streaming client measured.

use std::path::Path;
use std::time::Duration;

use capsule_cluster::client::{self, ReceivedEstimate, StreamOptions};
use capsule_cluster::eval;
use capsule_geometry::{Alignment, ErrorStats, PoseRelation, StampedPose, Trajectory, absolute_errors, associate};
use capsule_proto::v1;
use capsule_proto::v1::sessions_client::SessionsClient;

use crate::fixtures::*;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_stored_session_s_tum_export_gives_the_client_s_ate() {
    let clip = clip_async().await;
    let cluster = cluster(|_| {}).await;
    let mut fusion = fusion_client(&cluster).await;
    let id = format!("it-store-{}-{}", std::process::id(), capsule_store_now());
    let report = client::stream_session(
        &mut fusion,
        start(clip, &id, "magnetic-kalman"),
        clip.inputs.clone(),
        &StreamOptions::default(),
        &mut |_: &ReceivedEstimate| {},
    )
    .await;
    report.status.as_ref().unwrap();
    let poses = eval::poses_of(report.poses().map(|e| &e.estimate));
    let client_ate = eval::ate(&poses, |t| clip.truth_at(t)).unwrap();

    let mut sessions = SessionsClient::new(client::connect(&cluster.fusion_url()).await.unwrap());
    let completed =
        v1::ListSessionsRequest { status: v1::SessionStatus::Completed as i32, limit: 1000, ..Default::default() };
    let mut uid = None;
    for _ in 0..200 {
        let list = sessions.list_sessions(completed.clone()).await.unwrap().into_inner().sessions;
        uid = list.into_iter().find(|s| s.session_id == id).map(|s| s.uid);
        if uid.is_some() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let uid = uid.expect("the session reached the store");
    let mut stream = sessions
        .export_session(v1::ExportSessionRequest { uid, format: v1::ExportFormat::Tum as i32 })
        .await
        .unwrap()
        .into_inner();
    let mut tum = Vec::new();
    while let Some(chunk) = stream.message().await.unwrap() {
        tum.extend_from_slice(&chunk.data);
    }
    let exported = capsule_geometry::read_tum_str(&String::from_utf8(tum).unwrap(), Path::new("export.tum")).unwrap();
    assert_eq!(exported.len(), poses.len(), "every pose the client got is stored");
    let truth = Trajectory::new(
        poses
            .iter()
            .map(|(t, _)| StampedPose { timestamp_s: *t as f64 * 1e-9, pose: clip.truth_at(*t).unwrap() })
            .collect(),
    )
    .unwrap();
    let pairs = associate(&truth, &exported, 0.001).unwrap();
    let (r, e): (Vec<_>, Vec<_>) = pairs.into_iter().map(|(r, e)| (r.pose, e.pose)).unzip();
    let errors = absolute_errors(&r, &e, PoseRelation::TranslationPart, Alignment::None).unwrap();
    let rmse = ErrorStats::from_errors(&errors).unwrap().rmse;
    eprintln!(
        "exported TUM ATE {:.6} mm, client's {:.6} mm over {} poses",
        rmse * 1e3,
        client_ate.translation_rmse_m * 1e3,
        errors.len()
    );
    assert!((rmse - client_ate.translation_rmse_m).abs() < 1e-9, "{rmse} vs {client_ate:?}");
    cluster.shutdown_and_wait().await.unwrap();
}

fn capsule_store_now() -> u128 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos())
}
