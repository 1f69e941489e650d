//! Supervision of a session: the reader and the joiner run together, the first to fail ends
//! the session; then the downstream streams close, the recording finishes, and the outcome is
//! counted.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use capsule_proto::v1;
use tokio::sync::mpsc;
use tonic::{Status, Streaming};

use super::joiner::{Joiner, Snapshots};
use super::reader::{Reader, ReaderEnd};
use super::{Counts, Inner, Opened, Out};
use crate::error::{FusionError, InBand};
use crate::resume;
use crate::session::SessionCore;

/// How long a session whose downstream request stream closed waits for the downstream's own
/// error before reporting a generic one.
const DOWNSTREAM_ERROR_WAIT: Duration = Duration::from_secs(1);

impl Inner {
    /// Runs a started session to its end; the error, if any, is its final status.
    pub(super) async fn run_session(
        self: Arc<Self>,
        opened: Opened,
        inbound: Streaming<v1::SessionInput>,
        out: Out,
    ) -> Result<(), Status> {
        let Opened { setup, model, pre_tx, pre, mag, recording, log, live, resume } = opened;
        // Snapshots: a resumed session continues from its own, every session writes them.
        let (mut core, mut snapshots, mut resumed_notice) = (None, None, None);
        let (mut frames_done, mut samples_done) = (None, None);
        let mut writer = None;
        if let (Some(r), Some(store)) = (resume, self.resume.clone()) {
            let mut resumes = 0;
            let mut last_sample = None;
            let mut repeat = Vec::new();
            if let Some((snap, restored, approximate)) = r.from {
                repeat = snap.recent.clone();
                core = Some(restored);
                frames_done = Some(snap.after_frame);
                samples_done = snap.after_sample;
                last_sample = snap.after_sample;
                resumes = snap.resumes + 1;
                let mut what = Vec::new();
                if approximate {
                    what.push(format!(
                        "the {} filter restarts at the snapshot's estimate (its covariance and the classical VO's \
                         chain are not carried over)",
                        model.version()
                    ));
                }
                if let Some(why) = &r.magnetic_state_refused {
                    what.push(format!(
                        "the magnetic localizer refused the snapshot's state ({why}), so its stream restarts from \
                         the last well-fitted sample and relearns its self-calibration"
                    ));
                }
                if !what.is_empty() {
                    resumed_notice = Some(InBand {
                        code: v1::ErrorCode::Aborted,
                        reason: "resume",
                        message: format!(
                            "the session resumed after frame {} on another fusion replica: {}",
                            snap.after_frame,
                            what.join("; ")
                        ),
                        sequence: snap.after_frame,
                        timestamp_ns: snap.keyframe_ns,
                    });
                }
            }
            let w = Arc::new(resume::Writer::start(store, r.lease, self.metrics.clone()));
            writer = Some(w.clone());
            snapshots = Some(Snapshots {
                writer: w,
                start: r.start,
                identity: r.identity,
                model_version: model.version().to_string(),
                resumes,
                last_sample,
                recent: repeat.iter().rev().take(resume::RECENT_ANSWERS).rev().cloned().collect(),
                repeat,
            });
        }
        let counts = Arc::new(Counts::default());
        let queue_cap = self.config.frame_queue + 4;
        let (events_tx, events_rx) = mpsc::channel(queue_cap);
        let (mag_tx, mag_rx) = match mag {
            Some((tx, rx)) => (Some(tx), Some(rx)),
            None => (None, None),
        };
        let reader = Reader {
            setup: setup.clone(),
            pre_tx,
            mag_tx,
            events: events_tx,
            recording: recording.clone(),
            live: live.clone(),
            counts: counts.clone(),
            metrics: self.metrics.clone(),
            idle_timeout: self.config.idle_timeout(),
            frames_done,
            samples_done,
        };
        let vision_restarts_on_failover = matches!(model, crate::filter::Estimator::ClassicalVo);
        let core = match core {
            Some(c) => c,
            None => SessionCore::new(
                model,
                setup.clone(),
                Duration::from_millis(self.config.magnetic_timeout_ms),
                self.config.max_pending_magnetic,
            ),
        };
        let joiner = Joiner {
            core,
            pre,
            mag: mag_rx,
            out,
            engine: self.engine.clone(),
            recording: recording.clone(),
            log: log.clone(),
            live: live.clone(),
            counts: counts.clone(),
            metrics: self.metrics.clone(),
            every_frame: self.config.estimate_every_frame,
            checkpoints: self.config.magloc_checkpoints,
            names: (self.downstream.preprocess_name.clone(), self.downstream.magloc_name.clone()),
            queue_cap,
            magnetic_timeout: Duration::from_millis(self.config.magnetic_timeout_ms),
            pre_done: false,
            vision_restarts_on_failover,
            snapshots,
            resumed_notice: resumed_notice.take(),
            awaiting_checkpoint: None,
            checkpoint_id: 0,
        };
        let mut reader = Box::pin(reader.run(inbound));
        let mut joiner = Box::pin(joiner.run(events_rx));
        let shutdown = self.shutdown.clone();
        let result = tokio::select! {
            biased;
            () = shutdown.wait() => Err(FusionError::shutting_down()),
            r = &mut reader => match r {
                Ok(ReaderEnd::Finished) => tokio::select! {
                    biased;
                    () = shutdown.wait() => Err(FusionError::shutting_down()),
                    j = &mut joiner => j,
                },
                Ok(ReaderEnd::DownstreamClosed) => match tokio::time::timeout(DOWNSTREAM_ERROR_WAIT, &mut joiner).await {
                    Ok(Err(e)) => Err(e),
                    _ => Err(FusionError::Unavailable(format!(
                        "{} or {} closed the session's stream",
                        self.downstream.preprocess_name, self.downstream.magloc_name
                    ))),
                },
                Err(e) => Err(e),
            },
            j = &mut joiner => j,
        };
        // Dropping both closes the downstream streams; the last handle on the live view's
        // channels unadvertises them.
        drop(reader);
        drop(joiner);
        drop(live);
        let unanswered = |f: &AtomicU64, a: &AtomicU64| {
            i64::try_from(f.load(Ordering::Relaxed).saturating_sub(a.load(Ordering::Relaxed))).unwrap_or(0)
        };
        self.metrics.frames_in_flight.add(-unanswered(&counts.frames_forwarded, &counts.frames_answered));
        self.metrics.samples_in_flight.add(-unanswered(&counts.samples_forwarded, &counts.samples_answered));
        if let Some(r) = recording
            && let Ok(recorder) = Arc::try_unwrap(r.recorder)
        {
            let path = recorder.path().display().to_string();
            match recorder.finish().await {
                Ok(n) => tracing::info!(%path, messages = n, "recording finished"),
                Err(e) => {
                    self.metrics.recording_errors.inc();
                    tracing::warn!(%path, error = %e, "recording failed");
                }
            }
        }
        // The last snapshot written; a clean end removes it (nothing left to resume), any other
        // end keeps it for the client to resume (the lock is released either way).
        if let Some(w) = writer
            && let Ok(w) = Arc::try_unwrap(w)
            && let Some(lease) = w.finish().await
            && let Some(store) = &self.resume
            && (result.is_ok() || !store.has_snapshot(&lease))
        {
            // (A session that ended before its first snapshot leaves nothing to resume either.)
            store.remove(lease);
        }
        if let Some(log) = &log {
            use capsule_store::Status as S;
            match &result {
                Ok(()) => log.end(S::Completed, None),
                Err(FusionError::ClientGone) => log.end(S::Cancelled, Some("the client went away before `end`".into())),
                Err(e) => log.end(S::Failed, Some(e.to_string())),
            }
        }
        // The skeleton frees the slot before the client can see the stream end, so it may open
        // another.
        match result {
            Ok(()) => {
                self.metrics.ended(None);
                tracing::info!("session ended");
                Ok(())
            }
            Err(FusionError::ClientGone) => {
                self.metrics.ended(Some(tonic::Code::Cancelled));
                tracing::info!("session ended: the client went away");
                Ok(())
            }
            Err(e) => {
                let status = Status::from(e);
                self.metrics.ended(Some(status.code()));
                tracing::info!(code = ?status.code(), message = status.message(), "session ended");
                Err(status)
            }
        }
    }
}
