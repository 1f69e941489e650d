//! Metrics through the Prometheus project's `prometheus-client` crate: counters, gauges and
//! latency **histograms**, exposed in the Prometheus text format (0.0.4).
//!
//! A [`Registry`] is created once per service with a prefix (`magloc`), and hands out metric
//! handles (cheap clones over atomics) that the service keeps beside its code. Names get the
//! prefix: `registry.counter("samples_total", ..)` is `magloc_samples_total`. Several series of
//! one metric differ by constant labels (`counter_with_labels`).
//!
//! Latencies are Prometheus histograms (`_bucket{le=..}`, `_sum`, `_count`; buckets
//! [`latency_buckets_s`]: 10 us doubling to 10.5 s, then `+Inf`), which, unlike summaries, can be summed across
//! replicas and turned into percentiles by `histogram_quantile()`. Each histogram also keeps an
//! `hdrhistogram` of nanoseconds (3 significant digits) for the exact percentiles tests and
//! benchmarks read ([`Histogram::snapshot`]). [`serve_metrics`] answers `GET /metrics` over
//! HTTP/1.1 (axum).

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use hdrhistogram::Histogram as Hdr;
use prometheus_client::metrics::counter::Counter as PromCounter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge as PromGauge;
use prometheus_client::metrics::histogram::{Histogram as PromHistogram, exponential_buckets};

/// Largest latency the exact (hdr) histogram records, nanoseconds (longer ones are clamped).
const HISTOGRAM_MAX_NS: u64 = 3_600_000_000_000;
/// Significant decimal digits the exact histogram keeps.
const HISTOGRAM_SIGFIG: u8 = 3;
/// Smallest bucket bound of the exported latency histograms, seconds.
const LATENCY_BUCKET_START_S: f64 = 1e-5;
/// Number of finite buckets (each twice the previous: 10 us .. 10.5 s), besides `+Inf`.
const LATENCY_BUCKET_COUNT: u16 = 21;

/// The upper bounds of every exported latency histogram's buckets, seconds.
pub fn latency_buckets_s() -> Vec<f64> {
    exponential_buckets(LATENCY_BUCKET_START_S, 2.0, LATENCY_BUCKET_COUNT).collect()
}

/// A monotonically increasing count.
#[derive(Debug, Clone, Default)]
pub struct Counter(PromCounter);

impl Counter {
    /// Adds one.
    pub fn inc(&self) {
        self.0.inc();
    }

    /// Adds `n`.
    pub fn add(&self, n: u64) {
        self.0.inc_by(n);
    }

    /// The current count.
    pub fn get(&self) -> u64 {
        self.0.get()
    }
}

/// A value that goes up and down (for example streams in flight).
#[derive(Debug, Clone, Default)]
pub struct Gauge(PromGauge);

impl Gauge {
    /// Adds `n` (may be negative).
    pub fn add(&self, n: i64) {
        self.0.inc_by(n);
    }

    /// Sets the value.
    pub fn set(&self, v: i64) {
        self.0.set(v);
    }

    /// The current value.
    pub fn get(&self) -> i64 {
        self.0.get()
    }

    /// Adds one now and subtracts it when the guard drops (a stream's lifetime, for example).
    pub fn track(&self) -> GaugeGuard {
        self.add(1);
        GaugeGuard(self.clone())
    }
}

/// Decrements its gauge when dropped; see [`Gauge::track`].
#[derive(Debug)]
pub struct GaugeGuard(Gauge);

impl Drop for GaugeGuard {
    fn drop(&mut self) {
        self.0.add(-1);
    }
}

/// A latency histogram: exported with buckets, and kept exactly (nanoseconds, 3 significant
/// digits) for [`Histogram::snapshot`].
#[derive(Debug, Clone)]
pub struct Histogram {
    exported: PromHistogram,
    exact: Arc<Mutex<Hdr<u64>>>,
}

/// Percentiles of a histogram, for tests, logs and benchmarks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HistogramSnapshot {
    /// Values recorded.
    pub count: u64,
    /// Median.
    pub p50: Duration,
    /// 99th percentile.
    pub p99: Duration,
    /// Largest value.
    pub max: Duration,
    /// Mean.
    pub mean: Duration,
}

impl Histogram {
    fn new() -> Self {
        // Valid bounds by construction (low 1 < high, sigfig <= 5); fall back to auto-resizing.
        let hdr = Hdr::new_with_bounds(1, HISTOGRAM_MAX_NS, HISTOGRAM_SIGFIG)
            .or_else(|_| Hdr::new(HISTOGRAM_SIGFIG))
            .unwrap_or_else(|_| unreachable!("3 significant figures is a valid histogram precision"));
        Self { exported: PromHistogram::new(latency_buckets_s()), exact: Arc::new(Mutex::new(hdr)) }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Hdr<u64>> {
        // A panic while holding this lock cannot leave the histogram inconsistent.
        self.exact.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Records one duration.
    pub fn record(&self, d: Duration) {
        self.exported.observe(d.as_secs_f64());
        let ns = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX).clamp(1, HISTOGRAM_MAX_NS);
        self.lock().saturating_record(ns);
    }

    /// Percentiles so far.
    pub fn snapshot(&self) -> HistogramSnapshot {
        let h = self.lock();
        HistogramSnapshot {
            count: h.len(),
            p50: Duration::from_nanos(h.value_at_quantile(0.5)),
            p99: Duration::from_nanos(h.value_at_quantile(0.99)),
            max: Duration::from_nanos(h.max()),
            mean: Duration::from_nanos(h.mean() as u64),
        }
    }
}

type Labels = Vec<(String, String)>;

/// What a metric name is registered as.
#[derive(Debug, Clone)]
enum Kind {
    Counter(Counter),
    LabelledCounter(Family<Labels, PromCounter>),
    Gauge(Gauge),
    LabelledGauge(Family<Labels, PromGauge>),
    Histogram(Histogram),
}

#[derive(Debug)]
struct Inner {
    registry: prometheus_client::registry::Registry,
    metrics: HashMap<String, Kind>,
}

/// The metrics of one service. Cheap to clone; every clone shares the same metrics.
#[derive(Debug, Clone)]
pub struct Registry {
    inner: Arc<Mutex<Inner>>,
}

/// The name `prometheus-client` registers: counters get their `_total` from the encoder.
fn base_name<'a>(name: &'a str, kind: &Kind) -> &'a str {
    match kind {
        Kind::Counter(_) | Kind::LabelledCounter(_) => name.strip_suffix("_total").unwrap_or(name),
        Kind::Gauge(_) | Kind::LabelledGauge(_) | Kind::Histogram(_) => name,
    }
}

impl Registry {
    /// A registry whose metric names start with `prefix_` (empty: no prefix).
    pub fn new(prefix: &str) -> Self {
        let registry = if prefix.is_empty() {
            prometheus_client::registry::Registry::default()
        } else {
            prometheus_client::registry::Registry::with_prefix(prefix)
        };
        Self { inner: Arc::new(Mutex::new(Inner { registry, metrics: HashMap::new() })) }
    }

    /// The metric `name`, registering `make()` under it if it does not exist yet (so two parts
    /// of a service asking for the same metric share it).
    fn get_or_register(&self, name: &str, help: &str, make: impl FnOnce() -> Kind) -> Kind {
        let mut inner = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(kind) = inner.metrics.get(name) {
            return kind.clone();
        }
        let kind = make();
        // prometheus-client adds the full stop itself.
        let help = help.trim_end().trim_end_matches('.');
        let base = base_name(name, &kind).to_owned();
        match &kind {
            Kind::Counter(c) => inner.registry.register(base, help, c.0.clone()),
            Kind::LabelledCounter(f) => inner.registry.register(base, help, f.clone()),
            Kind::Gauge(g) => inner.registry.register(base, help, g.0.clone()),
            Kind::LabelledGauge(f) => inner.registry.register(base, help, f.clone()),
            Kind::Histogram(h) => inner.registry.register(base, help, h.exported.clone()),
        }
        inner.metrics.insert(name.to_owned(), kind.clone());
        kind
    }

    /// A counter (by convention its name ends in `_total`).
    pub fn counter(&self, name: &str, help: &str) -> Counter {
        match self.get_or_register(name, help, || Kind::Counter(Counter::default())) {
            Kind::Counter(c) => c,
            // The name is taken by another kind: hand out a detached counter rather than panic.
            _ => Counter::default(),
        }
    }

    /// A counter series with constant labels, e.g. `&[("reason", "nan")]`.
    pub fn counter_with_labels(&self, name: &str, help: &str, labels: &[(&str, &str)]) -> Counter {
        if labels.is_empty() {
            return self.counter(name, help);
        }
        match self.get_or_register(name, help, || Kind::LabelledCounter(Family::default())) {
            Kind::LabelledCounter(family) => {
                let labels: Labels = labels.iter().map(|(k, v)| ((*k).to_owned(), (*v).to_owned())).collect();
                Counter(family.get_or_create_owned(&labels))
            }
            _ => Counter::default(),
        }
    }

    /// A gauge.
    pub fn gauge(&self, name: &str, help: &str) -> Gauge {
        match self.get_or_register(name, help, || Kind::Gauge(Gauge::default())) {
            Kind::Gauge(g) => g,
            _ => Gauge::default(),
        }
    }

    /// A gauge series with constant labels, e.g. `&[("endpoint", "10.0.0.5:50052")]`.
    pub fn gauge_with_labels(&self, name: &str, help: &str, labels: &[(&str, &str)]) -> Gauge {
        if labels.is_empty() {
            return self.gauge(name, help);
        }
        match self.get_or_register(name, help, || Kind::LabelledGauge(Family::default())) {
            Kind::LabelledGauge(family) => {
                let labels: Labels = labels.iter().map(|(k, v)| ((*k).to_owned(), (*v).to_owned())).collect();
                Gauge(family.get_or_create_owned(&labels))
            }
            _ => Gauge::default(),
        }
    }

    /// A latency histogram (by convention its name ends in `_seconds`).
    pub fn histogram(&self, name: &str, help: &str) -> Histogram {
        match self.get_or_register(name, help, || Kind::Histogram(Histogram::new())) {
            Kind::Histogram(h) => h,
            _ => Histogram::new(),
        }
    }

    /// Every metric in the Prometheus text exposition format (version 0.0.4).
    pub fn render(&self) -> String {
        let inner = self.inner.lock().unwrap_or_else(PoisonError::into_inner);
        let mut out = String::new();
        if let Err(e) = prometheus_client::encoding::prometheus_text::encode(&mut out, &inner.registry) {
            // Writing into a String cannot fail; say so rather than panic if it ever does.
            tracing::warn!(error = %e, "encoding the metrics failed");
        }
        out
    }
}

/// Serves `GET /metrics` on `listener` until `shutdown` completes.
pub(crate) async fn serve_metrics(
    listener: tokio::net::TcpListener,
    registry: Registry,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    use axum::routing::get;
    let app = axum::Router::new().route(
        "/metrics",
        get(move || {
            let registry = registry.clone();
            async move {
                ([("content-type", prometheus_client::encoding::prometheus_text::CONTENT_TYPE)], registry.render())
            }
        }),
    );
    axum::serve(listener, app).with_graceful_shutdown(shutdown).await
}

/// Binds the metrics listener (separately, so port 0 can be reported before serving).
pub(crate) async fn bind_metrics(addr: SocketAddr) -> std::io::Result<tokio::net::TcpListener> {
    tokio::net::TcpListener::bind(addr).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_prometheus_text_with_histograms() {
        let r = Registry::new("svc");
        r.counter_with_labels("rejected_total", "Rejected samples.", &[("reason", "nan")]).add(2);
        r.counter_with_labels("rejected_total", "Rejected samples.", &[("reason", "count")]).inc();
        r.counter("plain_total", "Plain.").inc();
        let g = r.gauge("streams", "Streams in flight.");
        let guard = g.track();
        let h = r.histogram("fit_seconds", "Fit latency.");
        for us in 1..=100 {
            h.record(Duration::from_micros(us));
        }
        let text = r.render();
        assert!(text.contains("# TYPE svc_rejected_total counter"), "{text}");
        assert!(text.contains("svc_rejected_total{reason=\"nan\"} 2"), "{text}");
        assert!(text.contains("svc_rejected_total{reason=\"count\"} 1"), "{text}");
        assert_eq!(text.matches("# HELP svc_rejected_total").count(), 1);
        assert!(text.contains("# HELP svc_plain_total Plain.\n"), "{text}");
        assert!(text.contains("svc_plain_total 1"), "{text}");
        assert!(text.contains("svc_streams 1"), "{text}");
        assert!(text.contains("# TYPE svc_fit_seconds histogram"), "{text}");
        assert!(text.contains("svc_fit_seconds_count 100"), "{text}");
        // 10 of the 100 values are at most 10 us; all are below 160 us.
        let first = text.lines().find(|l| l.starts_with("svc_fit_seconds_bucket")).unwrap_or_default();
        assert!(first.ends_with("} 10"), "{first}");
        assert!(text.contains("svc_fit_seconds_bucket{le=\"+Inf\"} 100"), "{text}");
        drop(guard);
        assert_eq!(g.get(), 0);
        let snap = h.snapshot();
        assert_eq!(snap.count, 100);
        assert!(snap.p99 >= Duration::from_micros(98) && snap.p99 <= Duration::from_micros(100));
        // Asking again for the same series returns the same one.
        r.counter_with_labels("rejected_total", "Rejected samples.", &[("reason", "nan")]).inc();
        assert!(r.render().contains("svc_rejected_total{reason=\"nan\"} 3"));
    }
}
