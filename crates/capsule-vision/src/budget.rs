//! A CPU budget for one frame's work: a deadline and a cancel flag, checked between the
//! iterations of the expensive loops (Farneback's levels and iterations, between pipeline
//! stages), so that a frame whose parameters cost far more than expected, or whose stream is
//! gone, stops within one iteration instead of running to the end.
//!
//! The budget is set for the current thread by [`within`] (the service's CPU job runs one frame
//! on one thread); code that runs without one never stops early. A stopped computation returns
//! [`VisionError::Cancelled`] or [`VisionError::DeadlineExceeded`] before any state is changed
//! (the pipeline moves its reference only after a frame's work is done).

use std::cell::RefCell;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crate::error::{Result, VisionError};

/// A deadline and a cancel flag for the work of one frame.
#[derive(Debug, Clone)]
pub struct Budget {
    cancelled: Arc<AtomicBool>,
    started: Instant,
    limit: Option<Duration>,
}

impl Budget {
    /// A budget of `limit` (`None`: no deadline; counted from the start of [`within`]),
    /// cancelled through `flag`.
    pub fn new(limit: Option<Duration>, flag: Arc<AtomicBool>) -> Self {
        Self { cancelled: flag, started: Instant::now(), limit }
    }

    /// Why the work must stop now, if it must.
    pub fn check(&self) -> Result<()> {
        if self.cancelled.load(Ordering::Relaxed) {
            return Err(VisionError::Cancelled);
        }
        if let Some(limit) = self.limit
            && self.started.elapsed() > limit
        {
            return Err(VisionError::DeadlineExceeded {
                limit_ms: u64::try_from(limit.as_millis()).unwrap_or(u64::MAX),
            });
        }
        Ok(())
    }
}

thread_local! {
    static CURRENT: RefCell<Option<Budget>> = const { RefCell::new(None) };
}

/// Runs `work` on this thread under `budget` (restoring the previous budget afterwards).
pub fn within<T>(mut budget: Budget, work: impl FnOnce() -> T) -> T {
    budget.started = Instant::now();
    struct Restore(Option<Budget>);
    impl Drop for Restore {
        fn drop(&mut self) {
            let previous = self.0.take();
            CURRENT.with(|c| *c.borrow_mut() = previous);
        }
    }
    let previous = CURRENT.with(|c| c.borrow_mut().replace(budget));
    let _restore = Restore(previous);
    work()
}

/// Checks the current thread's budget (no budget: always fine).
pub fn check() -> Result<()> {
    CURRENT.with(|c| c.borrow().as_ref().map_or(Ok(()), Budget::check))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn a_budget_stops_work_by_flag_or_deadline_and_is_thread_scoped() {
        assert!(check().is_ok(), "no budget, no stop");
        let flag = Arc::new(AtomicBool::new(false));
        let r = within(Budget::new(None, flag.clone()), || {
            assert!(check().is_ok());
            flag.store(true, Ordering::Relaxed);
            check()
        });
        assert!(matches!(r, Err(VisionError::Cancelled)));
        assert!(check().is_ok(), "the budget ends with `within`");
        let r = within(Budget::new(Some(Duration::from_millis(1)), Arc::new(AtomicBool::new(false))), || {
            std::thread::sleep(Duration::from_millis(5));
            check()
        });
        assert!(matches!(r, Err(VisionError::DeadlineExceeded { limit_ms: 1 })), "{r:?}");
    }
}
