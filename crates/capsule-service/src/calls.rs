//! Concurrency caps on unary calls (`Locate`, `ListModels`, `GetModel`): streams have their
//! slots ([`crate::StreamSlots`]); a unary call that is cheap one at a time can still be sent by
//! the thousand, each holding a CPU job, a registry scan or a file read. A call beyond the cap
//! is answered `RESOURCE_EXHAUSTED` at once (it does not queue: a queue is where memory and
//! latency go), and its permit is returned when the call's work ends, answered or cancelled.

use std::sync::Arc;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// A cap on how many calls of one kind run at once.
#[derive(Debug, Clone)]
pub struct CallLimit {
    name: &'static str,
    flag: &'static str,
    permits: Arc<Semaphore>,
    max: usize,
}

/// A running call's place under its [`CallLimit`]; dropping it frees the place.
#[derive(Debug)]
pub struct CallPermit {
    _place: OwnedSemaphorePermit,
}

impl CallLimit {
    /// At most `max` (at least 1) concurrent `name` calls; `flag` is the option that sets it,
    /// for the refusal's message.
    pub fn new(name: &'static str, flag: &'static str, max: usize) -> Self {
        let max = max.max(1);
        Self { name, flag, permits: Arc::new(Semaphore::new(max)), max }
    }

    /// The cap.
    pub fn max(&self) -> usize {
        self.max
    }

    /// Calls running now.
    pub fn in_use(&self) -> usize {
        self.max - self.permits.available_permits()
    }

    /// A place for one call, or `RESOURCE_EXHAUSTED` naming the cap.
    pub fn try_enter(&self) -> Result<CallPermit, tonic::Status> {
        self.permits.clone().try_acquire_owned().map(|place| CallPermit { _place: place }).map_err(|_| {
            tonic::Status::resource_exhausted(format!(
                "{} {} calls are already running on this server, its limit ({}): retry after a short backoff, or \
                 ask the operator to raise it",
                self.max, self.name, self.flag
            ))
        })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn calls_beyond_the_cap_are_refused_at_once_and_places_come_back() {
        let limit = CallLimit::new("Locate", "--max-concurrent-locate", 2);
        let a = limit.try_enter().unwrap();
        let _b = limit.try_enter().unwrap();
        assert_eq!(limit.in_use(), 2);
        let e = limit.try_enter().unwrap_err();
        assert_eq!(e.code(), tonic::Code::ResourceExhausted);
        assert!(e.message().contains("2 Locate calls") && e.message().contains("--max-concurrent-locate"));
        drop(a);
        assert!(limit.try_enter().is_ok());
        assert_eq!(CallLimit::new("x", "--x", 0).max(), 1);
    }
}
