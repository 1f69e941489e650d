//! Simple metrics: counters, gauges and latency histograms, rendered as Prometheus text.
//!
//! A [`Registry`] is created once per service with a prefix (`magloc`), and hands out metric
//! handles (cheap clones over atomics or a mutex) that the service keeps beside its code.
//! Names get the prefix: `registry.counter("samples_total", ..)` is `magloc_samples_total`.
//! Several series of one metric differ by constant labels (`counter_with_labels`).
//! Histograms keep an `hdrhistogram` of nanoseconds (3 significant digits, 1 ns .. 1 hour)
//! and are exported as Prometheus summaries: quantiles 0.5, 0.9, 0.99 in seconds, `_sum` and
//! `_count`. [`serve_metrics`] answers `GET /metrics` over HTTP/1.1 (axum).

use std::fmt::Write as _;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicI64, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use hdrhistogram::Histogram as Hdr;

/// Largest latency a histogram records, nanoseconds (longer ones are clamped to it).
const HISTOGRAM_MAX_NS: u64 = 3_600_000_000_000;
/// Significant decimal digits a histogram keeps.
const HISTOGRAM_SIGFIG: u8 = 3;
/// Quantiles exported for every histogram.
const QUANTILES: [f64; 3] = [0.5, 0.9, 0.99];

/// A monotonically increasing count.
#[derive(Debug, Clone, Default)]
pub struct Counter(Arc<AtomicU64>);

impl Counter {
    /// Adds one.
    pub fn inc(&self) {
        self.add(1);
    }

    /// Adds `n`.
    pub fn add(&self, n: u64) {
        self.0.fetch_add(n, Ordering::Relaxed);
    }

    /// The current count.
    pub fn get(&self) -> u64 {
        self.0.load(Ordering::Relaxed)
    }
}

/// A value that goes up and down (for example streams in flight).
#[derive(Debug, Clone, Default)]
pub struct Gauge(Arc<AtomicI64>);

impl Gauge {
    /// Adds `n` (may be negative).
    pub fn add(&self, n: i64) {
        self.0.fetch_add(n, Ordering::Relaxed);
    }

    /// Sets the value.
    pub fn set(&self, v: i64) {
        self.0.store(v, Ordering::Relaxed);
    }

    /// The current value.
    pub fn get(&self) -> i64 {
        self.0.load(Ordering::Relaxed)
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

/// A latency histogram (nanosecond resolution, 3 significant digits).
#[derive(Debug, Clone)]
pub struct Histogram(Arc<Mutex<Hdr<u64>>>);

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
        Self(Arc::new(Mutex::new(hdr)))
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Hdr<u64>> {
        // A panic while holding this lock cannot leave the histogram inconsistent.
        self.0.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Records one duration.
    pub fn record(&self, d: Duration) {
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

#[derive(Debug, Clone)]
enum Kind {
    Counter(Counter),
    Gauge(Gauge),
    Histogram(Histogram),
}

impl Kind {
    fn type_name(&self) -> &'static str {
        match self {
            Kind::Counter(_) => "counter",
            Kind::Gauge(_) => "gauge",
            Kind::Histogram(_) => "summary",
        }
    }
}

#[derive(Debug, Clone)]
struct Series {
    name: String,
    help: String,
    labels: Vec<(String, String)>,
    kind: Kind,
}

/// The metrics of one service. Cheap to clone; every clone shares the same metrics.
#[derive(Debug, Clone)]
pub struct Registry {
    prefix: String,
    series: Arc<Mutex<Vec<Series>>>,
}

impl Registry {
    /// A registry whose metric names start with `prefix_` (empty: no prefix).
    pub fn new(prefix: &str) -> Self {
        Self { prefix: prefix.to_owned(), series: Arc::new(Mutex::new(Vec::new())) }
    }

    fn full_name(&self, name: &str) -> String {
        if self.prefix.is_empty() { name.to_owned() } else { format!("{}_{name}", self.prefix) }
    }

    /// Returns the series `name{labels}`, creating it with `make` if it does not exist yet (so
    /// two parts of a service asking for the same series share it).
    fn get_or_insert(&self, name: &str, help: &str, labels: &[(&str, &str)], make: impl FnOnce() -> Kind) -> Kind {
        let name = self.full_name(name);
        let labels: Vec<(String, String)> = labels.iter().map(|(k, v)| ((*k).to_owned(), (*v).to_owned())).collect();
        let mut series = self.series.lock().unwrap_or_else(PoisonError::into_inner);
        if let Some(s) = series.iter().find(|s| s.name == name && s.labels == labels) {
            return s.kind.clone();
        }
        let kind = make();
        series.push(Series { name, help: help.to_owned(), labels, kind: kind.clone() });
        kind
    }

    /// A counter (by convention its name ends in `_total`).
    pub fn counter(&self, name: &str, help: &str) -> Counter {
        self.counter_with_labels(name, help, &[])
    }

    /// A counter series with constant labels, e.g. `&[("reason", "nan")]`.
    pub fn counter_with_labels(&self, name: &str, help: &str, labels: &[(&str, &str)]) -> Counter {
        match self.get_or_insert(name, help, labels, || Kind::Counter(Counter::default())) {
            Kind::Counter(c) => c,
            // The name is taken by another kind: hand out a detached counter rather than panic.
            _ => Counter::default(),
        }
    }

    /// A gauge.
    pub fn gauge(&self, name: &str, help: &str) -> Gauge {
        match self.get_or_insert(name, help, &[], || Kind::Gauge(Gauge::default())) {
            Kind::Gauge(g) => g,
            _ => Gauge::default(),
        }
    }

    /// A latency histogram (by convention its name ends in `_seconds`).
    pub fn histogram(&self, name: &str, help: &str) -> Histogram {
        match self.get_or_insert(name, help, &[], || Kind::Histogram(Histogram::new())) {
            Kind::Histogram(h) => h,
            _ => Histogram::new(),
        }
    }

    /// Every metric in the Prometheus text exposition format (version 0.0.4).
    pub fn render(&self) -> String {
        let series = self.series.lock().unwrap_or_else(PoisonError::into_inner).clone();
        let mut out = String::new();
        let mut described: Vec<&str> = Vec::new();
        for s in &series {
            if !described.contains(&s.name.as_str()) {
                described.push(&s.name);
                let _ = writeln!(out, "# HELP {} {}", s.name, escape_help(&s.help));
                let _ = writeln!(out, "# TYPE {} {}", s.name, s.kind.type_name());
                // Keep every series of a metric together, as the format requires.
                for t in series.iter().filter(|t| t.name == s.name) {
                    render_series(&mut out, t);
                }
            }
        }
        out
    }
}

fn escape_help(help: &str) -> String {
    help.replace('\\', "\\\\").replace('\n', "\\n")
}

fn label_text(labels: &[(String, String)], extra: Option<(&str, String)>) -> String {
    let mut parts: Vec<String> = labels
        .iter()
        .map(|(k, v)| format!("{k}=\"{}\"", v.replace('\\', "\\\\").replace('"', "\\\"").replace('\n', "\\n")))
        .collect();
    if let Some((k, v)) = extra {
        parts.push(format!("{k}=\"{v}\""));
    }
    if parts.is_empty() { String::new() } else { format!("{{{}}}", parts.join(",")) }
}

fn render_series(out: &mut String, s: &Series) {
    match &s.kind {
        Kind::Counter(c) => {
            let _ = writeln!(out, "{}{} {}", s.name, label_text(&s.labels, None), c.get());
        }
        Kind::Gauge(g) => {
            let _ = writeln!(out, "{}{} {}", s.name, label_text(&s.labels, None), g.get());
        }
        Kind::Histogram(h) => {
            let h = h.lock();
            for q in QUANTILES {
                let v = if h.is_empty() { 0.0 } else { h.value_at_quantile(q) as f64 / 1e9 };
                let _ = writeln!(out, "{}{} {v}", s.name, label_text(&s.labels, Some(("quantile", q.to_string()))));
            }
            let sum = h.mean() * h.len() as f64 / 1e9;
            let _ = writeln!(out, "{}_sum{} {sum}", s.name, label_text(&s.labels, None));
            let _ = writeln!(out, "{}_count{} {}", s.name, label_text(&s.labels, None), h.len());
        }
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
            async move { ([("content-type", "text/plain; version=0.0.4")], registry.render()) }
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
    fn renders_prometheus_text() {
        let r = Registry::new("svc");
        r.counter_with_labels("rejected_total", "Rejected samples.", &[("reason", "nan")]).add(2);
        r.counter_with_labels("rejected_total", "Rejected samples.", &[("reason", "count")]).inc();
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
        assert!(text.contains("svc_streams 1"), "{text}");
        assert!(text.contains("svc_fit_seconds_count 100"), "{text}");
        assert!(text.contains("svc_fit_seconds{quantile=\"0.5\"} 0.00005"), "{text}");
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
