//! The synchronous core of a `Track` stream and of `Locate`: validated setup in, one
//! `MagneticPose` per sample out. Runs on the CPU pool; also used directly by `capsule locate`.

use std::time::Instant;

use capsule_magnetics::{Coil, Localizer, MagneticSetup, Sample, Tracker};
use capsule_proto::v1;
use capsule_service::stream::InputOrder;

use crate::config::SolverDefaults;
use crate::convert::{self, Layout};
use crate::error::{MaglocError, SampleError};

/// What one processed sample gave, for metrics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Rejected before fitting, with its metric label.
    Rejected(&'static str),
    /// Fitted, with the wire status.
    Fitted(v1::FitStatus),
}

/// The stream's fixed parts: layout, coils, solver.
#[derive(Debug, Clone)]
struct Setup {
    layout: Layout,
    setup: MagneticSetup,
}

fn build_setup(
    layout: &v1::SensorLayout,
    coils: &[Coil],
    coil_names: &[String],
    want_grid: bool,
) -> Result<Setup, String> {
    let layout = convert::layout_from_proto(layout, want_grid)?;
    if want_grid && layout.array.second_derivative(capsule_magnetics::EdgeHandling::Shifted, true).is_err() {
        return Err(format!(
            "differentiation needs a regular planar grid of at least 3x3 identical sensors listed row by row \
             along their x axis; this layout of {} sensors is not one (turn differentiate off)",
            layout.array.sensors().len()
        ));
    }
    let setup = MagneticSetup::new(layout.array.clone(), layout.background.clone(), coils)
        .map_err(|e| convert::describe(&e, &layout, coil_names))?;
    Ok(Setup { layout, setup })
}

/// One `Track` stream's state.
#[derive(Debug, Clone)]
pub struct TrackSession {
    coils: Vec<Coil>,
    coil_names: Vec<String>,
    differentiate: bool,
    stream: Setup,
    tracker: Tracker,
    /// The last sample that passed the ordering checks.
    order: InputOrder,
}

impl TrackSession {
    /// Validates a `start` message; errors are `InvalidStart` with a sentence naming the field.
    pub fn from_start(start: &v1::TrackStart, defaults: &SolverDefaults) -> Result<Self, MaglocError> {
        let invalid = |m: String| MaglocError::InvalidStart(format!("invalid start: {m}"));
        let layout = start
            .layout
            .as_ref()
            .ok_or_else(|| MaglocError::InvalidStart("invalid start: it has no sensor layout".into()))?;
        let differentiate = convert::differentiate(start.options.as_ref(), defaults);
        let (coils, coil_names) = convert::coils_from_proto(start.coils.as_ref()).map_err(invalid)?;
        let stream = build_setup(layout, &coils, &coil_names, differentiate).map_err(invalid)?;
        let config =
            convert::localizer_config(start.magnet.as_ref(), start.options.as_ref(), defaults).map_err(invalid)?;
        let localizer = Localizer::new(config).map_err(|e| invalid(e.to_string()))?;
        Ok(Self {
            coils,
            coil_names,
            differentiate,
            stream,
            tracker: Tracker::new(localizer),
            order: InputOrder::default(),
        })
    }

    /// Answers one sample: a fit, or a REJECTED pose with an in-band error. Never fails.
    pub fn process(&mut self, sample: &v1::HallSample) -> (v1::MagneticPose, Outcome) {
        let (seq, ts) = (sample.sequence, sample.timestamp_ns);
        let reject = |e: SampleError| {
            let outcome = Outcome::Rejected(e.reason);
            (convert::rejected_pose(seq, ts, &e), outcome)
        };
        if let Err(e) = self.order.check(seq, ts) {
            return reject(e);
        }
        let own;
        let setup = match &sample.layout {
            None => &self.stream,
            Some(layout) => match build_setup(layout, &self.coils, &self.coil_names, self.differentiate) {
                Ok(s) => {
                    own = s;
                    &own
                }
                Err(e) => return reject(SampleError::invalid("layout", format!("its layout is invalid: {e}"))),
            },
        };
        let started = Instant::now();
        let result =
            self.tracker.update(&setup.setup, &Sample::with_currents(&sample.values_t, &sample.coil_currents_a));
        let latency = u64::try_from(started.elapsed().as_nanos()).unwrap_or(u64::MAX);
        match result {
            Ok(est) => {
                let pose = convert::pose_to_proto(&est, seq, ts, latency);
                (pose, Outcome::Fitted(convert::fit_status(est.status)))
            }
            Err(e) => reject(convert::sample_error(&e, &setup.layout, &self.coil_names)),
        }
    }
}

/// Answers a `Locate` request: global initialization, or a fit from `initial_guess`.
pub fn locate(request: &v1::LocateRequest, defaults: &SolverDefaults) -> Result<v1::MagneticPose, MaglocError> {
    let invalid = |m: String| MaglocError::InvalidRequest(format!("invalid Locate request: {m}"));
    let sample = request.sample.as_ref().ok_or_else(|| invalid("it has no sample".into()))?;
    let layout = sample
        .layout
        .as_ref()
        .or(request.layout.as_ref())
        .ok_or_else(|| invalid("it has no sensor layout (in the request or its sample)".into()))?;
    let differentiate = convert::differentiate(request.options.as_ref(), defaults);
    let (coils, coil_names) = convert::coils_from_proto(request.coils.as_ref()).map_err(invalid)?;
    let setup = build_setup(layout, &coils, &coil_names, differentiate).map_err(invalid)?;
    let config =
        convert::localizer_config(request.magnet.as_ref(), request.options.as_ref(), defaults).map_err(invalid)?;
    let strength = match config.moment {
        capsule_magnetics::MomentModel::Known(s) => s,
        capsule_magnetics::MomentModel::Free => f64::NAN,
    };
    let localizer = Localizer::new(config).map_err(|e| invalid(e.to_string()))?;
    let prior =
        request.initial_guess.as_ref().map(|g| convert::initial_guess(g, strength)).transpose().map_err(invalid)?;
    let readings = Sample::with_currents(&sample.values_t, &sample.coil_currents_a);
    let started = Instant::now();
    let result = match prior {
        Some(prior) => localizer.track(&setup.setup, &readings, &prior),
        None => localizer.locate(&setup.setup, &readings),
    };
    let latency = u64::try_from(started.elapsed().as_nanos()).unwrap_or(u64::MAX);
    let est = result.map_err(|e| {
        invalid(format!("sample {}: {}", sample.sequence, convert::describe(&e, &setup.layout, &coil_names)))
    })?;
    Ok(convert::pose_to_proto(&est, sample.sequence, sample.timestamp_ns, latency))
}
