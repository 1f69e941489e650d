//! 5-DoF (optionally 6-DoF) dipole localization by Levenberg-Marquardt.
//!
//! **Parameters.** Position `(x, y, z)` (m) and the magnet's axis as two angles `(theta, phi)` in
//! a chart centred on the starting axis (see [`crate::dipole::axis_from_angles`]), plus the
//! moment's strength (A*m^2) when [`MomentModel::Free`]. The roll about the axis does not
//! change a dipole's field and is not estimated. The chart is re-centred and the fit polished
//! when the solution lands far from the chart's centre, so the poles are never approached.
//!
//! **Residuals.** `Raw`: model minus measured magnet field per channel (T). `SecondDerivative`:
//! the same, both passed through the grid's second-order differentiation operator (T/m^2, see
//! [`crate::diff`]). `WhitenedSecondDerivative`: the same through the decorrelated operator
//! (dimensionless, so T again). The model is differentiated with the very operator applied to the
//! data. Internally residuals are divided by the RMS of the measured features so the solver's
//! tolerances are scale-free.
//!
//! **Status tests**, in order: LM did not converge -> `Diverged`; outside the workspace grown by
//! `workspace_margin` -> `OutOfWorkspace`; condition number of the column-normalized `J^T J`
//! above `max_condition` -> `IllConditioned`; residual RMS above `max_normalized_residual`
//! times the expected noise RMS (if `noise_sigma` is set) or relative residual above
//! `max_relative_residual` (otherwise) -> `ResidualTooHigh`; for global fits, another distinct
//! refined solution (farther than `ambiguity_distance` or `ambiguity_angle`) with a cost below
//! `ambiguity_ratio` times the best -> `Ambiguous`. Before fitting, features no stronger than
//! noise (or all zero when the noise is unknown) give `NoSignal`.
//!
//! **Initialization.** With no prior ([`Localizer::locate`]), a grid search over the workspace
//! box: at each node the field is linear in the moment vector, so the best moment is a 3x3
//! linear solve; the grid's best local minima seed LM fits and the lowest cost wins. With a prior
//! ([`Localizer::track`]), one LM fit starts from it.
//!
//! **Status.** Every result carries a [`FitStatus`]; only `Ok` poses should be used.
//!
//! **Covariance.** `sigma^2 (J^T J)^-1`, with `J` the Jacobian of the (unscaled) residuals at the
//! solution in a chart centred on the estimated axis, and `sigma^2 = SSR / (m - n)`. Parameter
//! order `[x, y, z, a, b]` (+ `strength`), where the axis perturbation is
//! `axis + a t_a + b t_b` with `tangent_basis = [t_a, t_b]`. Checked against the scatter of
//! repeated noisy fits (`tests/simulated.rs`). For the plain differentiated residuals it ignores
//! the correlation the stencil introduces, so it is only indicative there; the whitened ones have
//! no such correlation.

use std::cell::Cell;
use std::f64::consts::FRAC_PI_2;

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::storage::Owned;
use nalgebra::{DMatrix, DVector, Dyn, Matrix3, Rotation3, Unit, UnitQuaternion, Vector3};

use crate::cylinder::cylinder_field_and_pose_jacobian;
use crate::diff::{EdgeHandling, SecondDerivative};
use crate::dipole::{axis_from_angles, chart_centred_on, dipole_field_and_pose_jacobian, dipole_matrix};
use crate::error::{Error, Result};
use crate::layout::Channel;
use crate::selfcal::{SelfCalConfig, SelfCalibration};
use crate::setup::{MagneticSetup, Sample};

/// Costs are in units of the features' mean square; below this per residual, two fits are
/// equally exact (a relative residual of 1e-6), whatever their ratio.
const AMBIGUITY_COST_FLOOR: f64 = 1e-12;

/// Axis-aligned box the magnet is searched in (m, world frame).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Workspace {
    /// Lower corner.
    pub min: Vector3<f64>,
    /// Upper corner.
    pub max: Vector3<f64>,
}

impl Workspace {
    /// Validates `min < max` componentwise and finiteness.
    pub fn new(min: Vector3<f64>, max: Vector3<f64>) -> Result<Self> {
        let ws = Self { min, max };
        ws.validate()?;
        Ok(ws)
    }

    fn validate(&self) -> Result<()> {
        let finite = self.min.iter().chain(self.max.iter()).all(|x| x.is_finite());
        if !finite || (0..3).any(|i| self.min[i] >= self.max[i]) {
            return Err(Error::InvalidConfig("workspace box must be finite with min < max".into()));
        }
        Ok(())
    }

    /// The workspace over the default 8 x 8 array (140 mm x 140 mm): x, y in [-50, 50] mm,
    /// z in [30, 90] mm above the sensor plane.
    pub fn default_above_grid() -> Self {
        Self { min: Vector3::new(-0.05, -0.05, 0.03), max: Vector3::new(0.05, 0.05, 0.09) }
    }

    /// Whether `p` lies in the box grown by `margin` on every side.
    pub fn contains(&self, p: &Vector3<f64>, margin: f64) -> bool {
        (0..3).all(|i| p[i] >= self.min[i] - margin && p[i] <= self.max[i] + margin)
    }
}

/// What is known about the moment's strength `|m|`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum MomentModel {
    /// Known strength (A*m^2): 5 parameters.
    Known(f64),
    /// Estimated with the pose: 6 parameters.
    Free,
}

/// The field model the fit assumes for the magnet.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub enum MagnetModel {
    /// A point dipole ([`crate::dipole`]).
    #[default]
    PointDipole,
    /// An axially magnetized cylinder of this radius and length (m), exact field through
    /// complete elliptic integrals ([`crate::cylinder`]). The global search's grid still uses
    /// the dipole (a linear solve per node); the refinement and covariance use the cylinder.
    Cylinder {
        /// Radius, m.
        radius: f64,
        /// Length along the magnetization, m.
        length: f64,
    },
}

/// Which residuals the fit minimizes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ResidualModel {
    /// The magnet's field per channel.
    #[default]
    Raw,
    /// The second normal derivative per grid node (planar grids only), see [`crate::diff`].
    SecondDerivative(EdgeHandling),
    /// The same, decorrelated by [`SecondDerivative::whitened`]: rejects affine and bilinear
    /// fields exactly, with raw fitting's noise level otherwise.
    WhitenedSecondDerivative(EdgeHandling),
}

/// Solver settings.
#[derive(Debug, Clone, PartialEq)]
pub struct LocalizerConfig {
    /// Where the magnet may be.
    pub workspace: Workspace,
    /// Known or estimated strength.
    pub moment: MomentModel,
    /// Residual model.
    pub residual: ResidualModel,
    /// Grid-search nodes along x, y, z for global initialization (each >= 1).
    pub init_grid: [usize; 3],
    /// Number of grid-search local minima refined by LM (>= 1).
    pub init_starts: usize,
    /// Without `noise_sigma`: a fit whose residual norm exceeds this fraction of the measured
    /// features' norm is `ResidualTooHigh`.
    pub max_relative_residual: f64,
    /// Per-channel noise standard deviation (T), if known: replaces the relative residual test by
    /// the normalized one, and enables the `NoSignal` test.
    pub noise_sigma: Option<f64>,
    /// With `noise_sigma`, a residual RMS above this multiple of the expected noise RMS is
    /// `ResidualTooHigh`.
    pub max_normalized_residual: f64,
    /// Largest acceptable condition number of the column-normalized `J^T J`.
    pub max_condition: f64,
    /// Distance (m) a solution may lie outside the workspace before it is `OutOfWorkspace`.
    pub workspace_margin: f64,
    /// A second distinct global solution whose cost is below `ambiguity_ratio` times the best
    /// makes the result `Ambiguous` (set to 1 to disable).
    pub ambiguity_ratio: f64,
    /// Solutions closer than this (m) and `ambiguity_angle` are the same solution.
    pub ambiguity_distance: f64,
    /// Axis angle (rad) within which two solutions are the same.
    pub ambiguity_angle: f64,
    /// LM tolerance (ftol = xtol = gtol), > 0.
    pub tolerance: f64,
    /// LM patience: at most `patience * (n + 1)` evaluations per run, > 0.
    pub patience: usize,
    /// The magnet's field model (default: point dipole).
    pub magnet: MagnetModel,
}

impl LocalizerConfig {
    /// Defaults for `workspace` and `moment`: raw residuals, an 8 x 8 x 5 search grid, 4 starts,
    /// 10 % relative residual, condition 1e12, 5 mm margin, ambiguity ratio 1.2 beyond 10 mm or
    /// 20 degrees.
    pub fn new(workspace: Workspace, moment: MomentModel) -> Self {
        Self {
            workspace,
            moment,
            residual: ResidualModel::Raw,
            init_grid: [8, 8, 5],
            init_starts: 4,
            max_relative_residual: 0.1,
            noise_sigma: None,
            max_normalized_residual: 5.0,
            max_condition: 1e12,
            workspace_margin: 0.005,
            ambiguity_ratio: 1.2,
            ambiguity_distance: 0.01,
            ambiguity_angle: 20f64.to_radians(),
            tolerance: 1e-10,
            patience: 50,
            magnet: MagnetModel::PointDipole,
        }
    }

    /// Sets the magnet's field model.
    #[must_use]
    pub fn with_magnet(mut self, magnet: MagnetModel) -> Self {
        self.magnet = magnet;
        self
    }

    /// Sets the residual model.
    #[must_use]
    pub fn with_residual(mut self, residual: ResidualModel) -> Self {
        self.residual = residual;
        self
    }

    /// Sets the per-channel noise standard deviation (T).
    #[must_use]
    pub fn with_noise_sigma(mut self, sigma: f64) -> Self {
        self.noise_sigma = Some(sigma);
        self
    }

    fn validate(&self) -> Result<()> {
        self.workspace.validate()?;
        let bad = |what: &str| Err(Error::InvalidConfig(what.to_owned()));
        if let MomentModel::Known(m) = self.moment
            && !(m.is_finite() && m > 0.0)
        {
            return bad("known moment strength must be finite and positive");
        }
        if self.init_grid.contains(&0) || self.init_grid.iter().product::<usize>() > 1_000_000 {
            return bad("init_grid needs 1..=1e6 nodes, each dimension >= 1");
        }
        if self.init_starts == 0 {
            return bad("init_starts must be >= 1");
        }
        let positive = [
            self.max_relative_residual,
            self.max_normalized_residual,
            self.max_condition,
            self.tolerance,
            self.ambiguity_ratio,
        ];
        if positive.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
            return bad("thresholds and tolerance must be finite and positive");
        }
        let non_negative = [self.workspace_margin, self.ambiguity_distance, self.ambiguity_angle];
        if non_negative.iter().any(|x| !(x.is_finite() && *x >= 0.0)) {
            return bad("margins must be finite and non-negative");
        }
        if let Some(s) = self.noise_sigma
            && !(s.is_finite() && s > 0.0)
        {
            return bad("noise_sigma must be finite and positive");
        }
        if self.patience == 0 {
            return bad("patience must be >= 1");
        }
        if let MagnetModel::Cylinder { radius, length } = self.magnet
            && !(radius.is_finite() && radius > 0.0 && length.is_finite() && length > 0.0)
        {
            return bad("cylinder radius and length must be finite and positive");
        }
        Ok(())
    }
}

/// A magnet pose without roll: position, axis and strength.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MagnetPose {
    /// Position (m, world).
    pub position: Vector3<f64>,
    /// Direction of the moment (world).
    pub axis: Unit<Vector3<f64>>,
    /// `|m|` (A*m^2).
    pub strength: f64,
}

impl MagnetPose {
    /// The moment vector (A*m^2).
    pub fn moment(&self) -> Vector3<f64> {
        self.axis.into_inner() * self.strength
    }

    /// Orientation with the unobservable roll fixed by the rule: the minimal rotation taking
    /// `+z` to the axis (for an axis exactly along `-z`, a half turn about `+x`).
    pub fn orientation(&self) -> UnitQuaternion<f64> {
        quaternion_from_axis(&self.axis)
    }
}

/// The minimal rotation taking `+z` to `axis` (a half turn about `+x` when `axis == -z`).
pub fn quaternion_from_axis(axis: &Unit<Vector3<f64>>) -> UnitQuaternion<f64> {
    UnitQuaternion::rotation_between(&Vector3::z(), &axis.into_inner())
        .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI))
}

/// Outcome of a fit. Only `Ok` poses are reliable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FitStatus {
    /// Converged, inside the workspace, well conditioned, residual acceptable, unambiguous.
    Ok,
    /// The measured magnet field is indistinguishable from noise (or zero).
    NoSignal,
    /// LM failed (numerical failure or iteration limit).
    Diverged,
    /// The solution lies outside the workspace.
    OutOfWorkspace,
    /// `J^T J` is (nearly) singular: the layout or pose does not determine the parameters.
    IllConditioned,
    /// The model does not explain the data.
    ResidualTooHigh,
    /// Another, distinct pose explains the data about as well.
    Ambiguous,
}

/// How a fit was started.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FitMethod {
    /// From the previous estimate.
    Tracking,
    /// From a grid search over the workspace, refining `starts` candidates.
    Global {
        /// LM runs made.
        starts: usize,
    },
}

/// A localization result.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// Whether the pose can be trusted.
    pub status: FitStatus,
    /// How the fit was started.
    pub method: FitMethod,
    /// Position (m), axis and strength (A*m^2; the known value under `MomentModel::Known`).
    pub pose: MagnetPose,
    /// Orientation, roll fixed by [`quaternion_from_axis`]'s rule.
    pub orientation: UnitQuaternion<f64>,
    /// RMS of the residuals at the solution (T for `Raw` and `WhitenedSecondDerivative`, T/m^2
    /// for `SecondDerivative`).
    pub residual_rms: f64,
    /// Residual norm divided by the measured features' norm.
    pub relative_residual: f64,
    /// Number of residuals.
    pub residual_count: usize,
    /// LM iterations (Jacobian evaluations) of the winning run, re-centrings included.
    pub iterations: usize,
    /// Residual evaluations over every LM run of this call.
    pub evaluations: usize,
    /// Condition number of the column-normalized `J^T J`.
    pub condition: f64,
    /// Covariance, order `[x, y, z, a, b]` (+ strength); see the module documentation. Infinite
    /// diagonal if `J^T J` is singular.
    pub covariance: DMatrix<f64>,
    /// Unit tangents `[t_a, t_b]` orthogonal to the axis, defining `a` and `b`.
    pub tangent_basis: [Vector3<f64>; 2],
}

impl Estimate {
    /// Whether `status == Ok`.
    pub fn is_ok(&self) -> bool {
        self.status == FitStatus::Ok
    }

    /// Position (m).
    pub fn position(&self) -> Vector3<f64> {
        self.pose.position
    }

    /// Axis.
    pub fn axis(&self) -> Unit<Vector3<f64>> {
        self.pose.axis
    }
}

/// The data of one fit: channel geometry, optional operator, measured features.
struct Prepared<'a> {
    channels: &'a [Channel],
    op: Option<&'a SecondDerivative>,
    /// Measured features divided by `scale`.
    target: DVector<f64>,
    /// RMS of the measured features (their unit); residuals are divided by it.
    scale: f64,
    /// The magnet's field model.
    magnet: MagnetModel,
}

impl Prepared<'_> {
    fn features(&self) -> usize {
        self.target.len()
    }
}

/// The LM problem. Parameters `[x, y, z, theta, phi]` (+ strength).
struct DipoleFit<'a, 'b> {
    data: &'b Prepared<'a>,
    chart: Rotation3<f64>,
    known_strength: Option<f64>,
    params: DVector<f64>,
    jacobian_calls: Cell<usize>,
}

impl<'a, 'b> DipoleFit<'a, 'b> {
    /// The problem parametrized around `pose`: the axis chart is centred on its axis, so the
    /// angles start at the chart's centre `(pi/2, 0)`.
    fn at(data: &'b Prepared<'a>, pose: &MagnetPose, known_strength: Option<f64>) -> Self {
        let mut params = vec![pose.position.x, pose.position.y, pose.position.z, FRAC_PI_2, 0.0];
        if known_strength.is_none() {
            params.push(pose.strength);
        }
        Self {
            data,
            chart: chart_centred_on(&pose.axis),
            known_strength,
            params: DVector::from_vec(params),
            jacobian_calls: Cell::new(0),
        }
    }

    fn n_params(&self) -> usize {
        if self.known_strength.is_some() { 5 } else { 6 }
    }

    fn strength(&self) -> f64 {
        match self.known_strength {
            Some(s) => s,
            None => self.params[5],
        }
    }

    fn position(&self) -> Vector3<f64> {
        Vector3::new(self.params[0], self.params[1], self.params[2])
    }

    /// Model value (and optionally derivative row) of every channel.
    fn channel_model(&self, with_jacobian: bool) -> Option<(Vec<f64>, Vec<[f64; 6]>)> {
        let p = self.position();
        let (theta, phi, strength) = (self.params[3], self.params[4], self.strength());
        let mut values = Vec::with_capacity(self.data.channels.len());
        let mut rows = Vec::with_capacity(if with_jacobian { self.data.channels.len() } else { 0 });
        for ch in self.data.channels {
            let (b, j) = match self.data.magnet {
                MagnetModel::PointDipole => {
                    dipole_field_and_pose_jacobian(&ch.position, &p, &self.chart, theta, phi, strength)
                }
                MagnetModel::Cylinder { radius, length } => cylinder_field_and_pose_jacobian(
                    &ch.position,
                    &p,
                    &self.chart,
                    theta,
                    phi,
                    strength,
                    radius,
                    length,
                ),
            };
            let n = ch.direction.into_inner();
            values.push(n.dot(&b));
            if with_jacobian {
                let row = j.tr_mul(&n);
                rows.push([row[0], row[1], row[2], row[3], row[4], row[5]]);
            }
        }
        if values.iter().all(|v| v.is_finite()) { Some((values, rows)) } else { None }
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for DipoleFit<'_, '_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, x: &DVector<f64>) {
        self.params.copy_from(x);
    }

    fn params(&self) -> DVector<f64> {
        self.params.clone()
    }

    fn residuals(&self) -> Option<DVector<f64>> {
        let (values, _) = self.channel_model(false)?;
        let inv = 1.0 / self.data.scale;
        let m = self.data.features();
        let mut r = DVector::zeros(m);
        match self.data.op {
            None => {
                for i in 0..m {
                    r[i] = values[i] * inv - self.data.target[i];
                }
            }
            Some(op) => {
                for i in 0..m {
                    let v: f64 = op.row(i).map(|(c, k)| k * values[c]).sum();
                    r[i] = v * inv - self.data.target[i];
                }
            }
        }
        Some(r)
    }

    fn jacobian(&self) -> Option<DMatrix<f64>> {
        self.jacobian_calls.set(self.jacobian_calls.get() + 1);
        let (_, rows) = self.channel_model(true)?;
        let n = self.n_params();
        let inv = 1.0 / self.data.scale;
        let m = self.data.features();
        let mut jac = DMatrix::zeros(m, n);
        match self.data.op {
            None => {
                for (i, row) in rows.iter().enumerate() {
                    for j in 0..n {
                        jac[(i, j)] = row[j] * inv;
                    }
                }
            }
            Some(op) => {
                for i in 0..m {
                    for (c, k) in op.row(i) {
                        for j in 0..n {
                            jac[(i, j)] += k * rows[c][j] * inv;
                        }
                    }
                }
            }
        }
        if jac.iter().all(|v| v.is_finite()) { Some(jac) } else { None }
    }
}

/// Result of one LM refinement from a start.
#[derive(Debug, Clone, Copy)]
struct Refined {
    pose: MagnetPose,
    /// Sum of squared scaled residuals.
    cost: f64,
    converged: bool,
    iterations: usize,
    evaluations: usize,
}

/// The localizer: configuration plus the fitting procedures. Stateless and `Sync`; one
/// instance may serve many threads.
#[derive(Debug, Clone)]
pub struct Localizer {
    config: LocalizerConfig,
}

impl Localizer {
    /// Validates the configuration.
    pub fn new(config: LocalizerConfig) -> Result<Self> {
        config.validate()?;
        Ok(Self { config })
    }

    /// The configuration.
    pub fn config(&self) -> &LocalizerConfig {
        &self.config
    }

    fn n_params(&self) -> usize {
        match self.config.moment {
            MomentModel::Known(_) => 5,
            MomentModel::Free => 6,
        }
    }

    fn prepare<'a>(&self, setup: &'a MagneticSetup, sample: &Sample<'_>) -> Result<Prepared<'a>> {
        let field = setup.magnet_field(sample)?;
        let op = match self.config.residual {
            ResidualModel::Raw => None,
            ResidualModel::SecondDerivative(edges) => Some(setup.array().second_derivative(edges, false)?),
            ResidualModel::WhitenedSecondDerivative(edges) => Some(setup.array().second_derivative(edges, true)?),
        };
        let features = match op {
            None => field,
            Some(op) => op.apply(&field).ok_or(Error::NotAGrid)?,
        };
        if features.len() < self.n_params() + 1 {
            return Err(Error::TooFewResiduals { residuals: features.len(), parameters: self.n_params() });
        }
        let rms = (features.iter().map(|v| v * v).sum::<f64>() / features.len() as f64).sqrt();
        let scale = if rms > 0.0 && rms.is_finite() { rms } else { 1.0 };
        Ok(Prepared {
            channels: setup.array().channels(),
            op,
            target: DVector::from_iterator(features.len(), features.iter().map(|v| v / scale)),
            scale,
            magnet: self.config.magnet,
        })
    }

    /// Expected RMS of the features from channel noise alone, if the noise is known.
    fn noise_rms(&self, data: &Prepared<'_>) -> Option<f64> {
        let sigma = self.config.noise_sigma?;
        Some(sigma * data.op.map_or(1.0, SecondDerivative::noise_gain))
    }

    fn no_signal(&self, data: &Prepared<'_>) -> bool {
        match self.noise_rms(data) {
            // Mean square of the features against what noise alone gives, with a margin of
            // four standard deviations of a chi-square mean of `m` terms.
            Some(noise) => {
                let m = data.features() as f64;
                data.scale * data.scale < noise * noise * (1.0 + 4.0 * (2.0 / m).sqrt())
            }
            None => data.target.iter().all(|v| *v == 0.0),
        }
    }

    /// Locates the magnet with no prior: grid search over the workspace, then LM from the best
    /// candidates.
    pub fn locate(&self, setup: &MagneticSetup, sample: &Sample<'_>) -> Result<Estimate> {
        let data = self.prepare(setup, sample)?;
        if self.no_signal(&data) {
            return Ok(self.unusable(&data, FitStatus::NoSignal, None, FitMethod::Global { starts: 0 }));
        }
        let starts = self.grid_search(&data);
        let mut refined: Vec<Refined> = starts.iter().map(|s| self.refine(&data, s)).collect();
        let evaluations = refined.iter().map(|r| r.evaluations).sum();
        let margin = self.config.workspace_margin;
        refined.sort_by(|a, b| {
            let key = |r: &Refined| {
                let usable = r.converged && self.config.workspace.contains(&r.pose.position, margin);
                (!usable, r.cost)
            };
            let (ka, kb) = (key(a), key(b));
            ka.0.cmp(&kb.0).then(ka.1.total_cmp(&kb.1))
        });
        let method = FitMethod::Global { starts: refined.len() };
        let Some(best) = refined.first().copied() else {
            return Ok(self.unusable(&data, FitStatus::Diverged, None, method));
        };
        let mut estimate = self.finish(&data, &best, method, evaluations);
        if estimate.status == FitStatus::Ok {
            let rival = refined[1..].iter().find(|r| {
                r.converged
                    && self.config.workspace.contains(&r.pose.position, margin)
                    && self.distinct(&r.pose, &best.pose)
            });
            if let Some(rival) = rival
                && rival.cost < best.cost * self.config.ambiguity_ratio + AMBIGUITY_COST_FLOOR * data.features() as f64
            {
                estimate.status = FitStatus::Ambiguous;
            }
        }
        Ok(estimate)
    }

    /// Refines `prior` (the previous estimate) by one LM fit.
    pub fn track(&self, setup: &MagneticSetup, sample: &Sample<'_>, prior: &MagnetPose) -> Result<Estimate> {
        if !prior.position.iter().all(|x| x.is_finite())
            || !prior.axis.iter().all(|x| x.is_finite())
            || !prior.strength.is_finite()
        {
            return Err(Error::InvalidPrior("prior pose is not finite".into()));
        }
        let data = self.prepare(setup, sample)?;
        if self.no_signal(&data) {
            return Ok(self.unusable(&data, FitStatus::NoSignal, Some(prior), FitMethod::Tracking));
        }
        let mut start = *prior;
        if let MomentModel::Known(m) = self.config.moment {
            start.strength = m;
        } else if start.strength.is_nan() || start.strength <= 0.0 {
            start.strength = self.linear_strength(&data, &start.position).unwrap_or(1.0);
        }
        let refined = self.refine(&data, &start);
        Ok(self.finish(&data, &refined, FitMethod::Tracking, refined.evaluations))
    }

    fn distinct(&self, a: &MagnetPose, b: &MagnetPose) -> bool {
        (a.position - b.position).norm() > self.config.ambiguity_distance
            || a.axis.dot(&b.axis).clamp(-1.0, 1.0).acos() > self.config.ambiguity_angle
    }

    /// Feature rows of the linear map moment -> features at magnet position `p`, and the
    /// normal equations. Returns `(A^T A, A^T y)`.
    fn normal_equations(
        &self,
        data: &Prepared<'_>,
        p: &Vector3<f64>,
        rows: &mut Vec<Vector3<f64>>,
    ) -> (Matrix3<f64>, Vector3<f64>) {
        rows.clear();
        for ch in data.channels {
            let g = dipole_matrix(p, &ch.position);
            rows.push(g.tr_mul(&ch.direction.into_inner()) / data.scale);
        }
        let mut ata = Matrix3::zeros();
        let mut aty = Vector3::zeros();
        let mut accumulate = |a: Vector3<f64>, y: f64| {
            ata += a * a.transpose();
            aty += a * y;
        };
        match data.op {
            None => {
                for (a, y) in rows.iter().zip(data.target.iter()) {
                    accumulate(*a, *y);
                }
            }
            Some(op) => {
                for i in 0..op.outputs() {
                    let a: Vector3<f64> = op.row(i).map(|(c, k)| rows[c] * k).sum();
                    accumulate(a, data.target[i]);
                }
            }
        }
        (ata, aty)
    }

    fn linear_strength(&self, data: &Prepared<'_>, p: &Vector3<f64>) -> Option<f64> {
        let mut rows = Vec::new();
        let (ata, aty) = self.normal_equations(data, p, &mut rows);
        let m = ata.cholesky()?.solve(&aty);
        let s = m.norm();
        (s.is_finite() && s > 0.0).then_some(s)
    }

    /// Grid search: cost of the best moment at each node; the lowest local minima become starts.
    fn grid_search(&self, data: &Prepared<'_>) -> Vec<MagnetPose> {
        let [nx, ny, nz] = self.config.init_grid;
        let ws = &self.config.workspace;
        let step = (ws.max - ws.min).component_div(&Vector3::new(nx as f64, ny as f64, nz as f64));
        let yty = data.target.norm_squared();
        let mut nodes: Vec<(f64, MagnetPose)> = Vec::with_capacity(nx * ny * nz);
        let mut rows = Vec::with_capacity(data.channels.len());
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let p = ws.min + Vector3::new(i as f64 + 0.5, j as f64 + 0.5, k as f64 + 0.5).component_mul(&step);
                    let (ata, aty) = self.normal_equations(data, &p, &mut rows);
                    let candidate = ata.cholesky().map(|c| c.solve(&aty)).and_then(|m_ls| {
                        let s = m_ls.norm();
                        if !(s.is_finite() && s > 0.0) {
                            return None;
                        }
                        let m = match self.config.moment {
                            MomentModel::Known(strength) => m_ls * (strength / s),
                            MomentModel::Free => m_ls,
                        };
                        // ||y - A m||^2 with the scaled unit of the target.
                        let cost = yty - 2.0 * m.dot(&aty) + (m.transpose() * ata * m)[0];
                        // Rows and target share the scale, so `m` is in A*m^2.
                        let strength = m.norm();
                        Some((cost, MagnetPose { position: p, axis: Unit::new_normalize(m), strength }))
                    });
                    nodes.push(candidate.unwrap_or((
                        f64::INFINITY,
                        MagnetPose { position: p, axis: Vector3::z_axis(), strength: 0.0 },
                    )));
                }
            }
        }
        let index = |i: usize, j: usize, k: usize| (k * ny + j) * nx + i;
        let mut minima: Vec<(f64, MagnetPose)> = Vec::new();
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let (cost, pose) = nodes[index(i, j, k)];
                    if !cost.is_finite() {
                        continue;
                    }
                    let mut is_min = true;
                    'neighbours: for dk in -1i64..=1 {
                        for dj in -1i64..=1 {
                            for di in -1i64..=1 {
                                let (ii, jj, kk) = (i as i64 + di, j as i64 + dj, k as i64 + dk);
                                if (di, dj, dk) == (0, 0, 0)
                                    || ii < 0
                                    || jj < 0
                                    || kk < 0
                                    || ii >= nx as i64
                                    || jj >= ny as i64
                                    || kk >= nz as i64
                                {
                                    continue;
                                }
                                if nodes[index(ii as usize, jj as usize, kk as usize)].0 < cost {
                                    is_min = false;
                                    break 'neighbours;
                                }
                            }
                        }
                    }
                    if is_min {
                        minima.push((cost, pose));
                    }
                }
            }
        }
        minima.sort_by(|a, b| a.0.total_cmp(&b.0));
        minima.truncate(self.config.init_starts);
        if minima.is_empty() {
            // Every node failed (e.g. a degenerate layout): start from the workspace centre.
            let centre = (ws.min + ws.max) / 2.0;
            let strength = match self.config.moment {
                MomentModel::Known(s) => s,
                MomentModel::Free => self.linear_strength(data, &centre).unwrap_or(1.0),
            };
            minima.push((0.0, MagnetPose { position: centre, axis: Vector3::z_axis(), strength }));
        }
        minima.into_iter().map(|(_, pose)| pose).collect()
    }

    fn lm(&self) -> LevenbergMarquardt<f64> {
        LevenbergMarquardt::new()
            .with_ftol(self.config.tolerance)
            .with_xtol(self.config.tolerance)
            .with_gtol(self.config.tolerance)
            .with_patience(self.config.patience)
    }

    /// LM from `start`, re-centring the axis chart when the solution moves far from its centre.
    fn refine(&self, data: &Prepared<'_>, start: &MagnetPose) -> Refined {
        let known = match self.config.moment {
            MomentModel::Known(s) => Some(s),
            MomentModel::Free => None,
        };
        let mut pose = *start;
        let mut iterations = 0;
        let mut evaluations = 0;
        let mut cost = f64::INFINITY;
        let mut converged = false;
        for _ in 0..4 {
            let problem = DipoleFit::at(data, &pose, known);
            let chart = problem.chart;
            let (problem, report) = self.lm().minimize(problem);
            iterations += problem.jacobian_calls.get();
            evaluations += report.number_of_evaluations;
            let x = &problem.params;
            if !x.iter().all(|v| v.is_finite()) {
                converged = false;
                break;
            }
            let (u, _, _) = axis_from_angles(&chart, x[3], x[4]);
            let mut axis = Unit::new_normalize(u);
            let mut strength = match known {
                Some(s) => s,
                None => x[5],
            };
            if strength < 0.0 {
                axis = -axis;
                strength = -strength;
            }
            pose = MagnetPose { position: Vector3::new(x[0], x[1], x[2]), axis, strength };
            cost = 2.0 * report.objective_function;
            converged = report.termination.was_successful();
            let off_centre = (x[3] - FRAC_PI_2).abs().max(x[4].abs());
            if !converged || off_centre < 0.3 {
                break;
            }
        }
        Refined { pose, cost, converged, iterations, evaluations }
    }

    /// Diagnostics, covariance and status at a refined pose.
    fn finish(&self, data: &Prepared<'_>, refined: &Refined, method: FitMethod, evaluations: usize) -> Estimate {
        let known = match self.config.moment {
            MomentModel::Known(s) => Some(s),
            MomentModel::Free => None,
        };
        let pose = refined.pose;
        let problem = DipoleFit::at(data, &pose, known);
        let chart = problem.chart;
        let (_, t_theta, t_phi) = axis_from_angles(&chart, FRAC_PI_2, 0.0);
        let n = problem.n_params();
        let m = data.features();
        let mut estimate = Estimate {
            status: FitStatus::Diverged,
            method,
            pose,
            orientation: pose.orientation(),
            residual_rms: f64::INFINITY,
            relative_residual: f64::INFINITY,
            residual_count: m,
            iterations: refined.iterations,
            evaluations,
            condition: f64::INFINITY,
            covariance: DMatrix::from_diagonal_element(n, n, f64::INFINITY),
            tangent_basis: [t_theta, t_phi],
        };
        let (Some(r), Some(j)) = (problem.residuals(), problem.jacobian()) else {
            return estimate;
        };
        // Back to physical units.
        let r = r * data.scale;
        let j = j * data.scale;
        let ssr = r.norm_squared();
        estimate.residual_rms = (ssr / m as f64).sqrt();
        let signal = data.target.norm() * data.scale;
        estimate.relative_residual = if signal > 0.0 { ssr.sqrt() / signal } else { f64::INFINITY };

        let jtj = j.tr_mul(&j);
        let norms: Vec<f64> = (0..n).map(|c| jtj[(c, c)].sqrt()).collect();
        let mut normalized = jtj.clone();
        for a in 0..n {
            for b in 0..n {
                normalized[(a, b)] /= norms[a] * norms[b];
            }
        }
        let condition = if normalized.iter().all(|v| v.is_finite()) {
            normalized
                .try_symmetric_eigen(1e-14, 200)
                .map(|e| {
                    let max = e.eigenvalues.max();
                    let min = e.eigenvalues.min();
                    if min > 0.0 { max / min } else { f64::INFINITY }
                })
                .unwrap_or(f64::INFINITY)
        } else {
            f64::INFINITY
        };
        estimate.condition = condition;
        let dof = (m - n).max(1) as f64;
        if let Some(chol) = jtj.clone().cholesky() {
            estimate.covariance = chol.inverse() * (ssr / dof);
        }

        let margin = self.config.workspace_margin;
        estimate.status = if !refined.converged {
            FitStatus::Diverged
        } else if !self.config.workspace.contains(&pose.position, margin) {
            FitStatus::OutOfWorkspace
        } else if condition.is_nan() || condition > self.config.max_condition {
            FitStatus::IllConditioned
        } else if self.residual_too_high(data, &estimate) {
            FitStatus::ResidualTooHigh
        } else {
            FitStatus::Ok
        };
        estimate
    }

    /// With known noise, the residual RMS against the noise's; otherwise the relative residual.
    fn residual_too_high(&self, data: &Prepared<'_>, estimate: &Estimate) -> bool {
        match self.noise_rms(data) {
            Some(noise) => {
                estimate.residual_rms.is_nan() || estimate.residual_rms > self.config.max_normalized_residual * noise
            }
            None => {
                estimate.relative_residual.is_nan() || estimate.relative_residual > self.config.max_relative_residual
            }
        }
    }

    fn unusable(
        &self,
        data: &Prepared<'_>,
        status: FitStatus,
        prior: Option<&MagnetPose>,
        method: FitMethod,
    ) -> Estimate {
        let ws = &self.config.workspace;
        let pose = prior.copied().unwrap_or(MagnetPose {
            position: (ws.min + ws.max) / 2.0,
            axis: Vector3::z_axis(),
            strength: match self.config.moment {
                MomentModel::Known(s) => s,
                MomentModel::Free => 0.0,
            },
        });
        let n = self.n_params();
        let chart = chart_centred_on(&pose.axis);
        let (_, t_theta, t_phi) = axis_from_angles(&chart, FRAC_PI_2, 0.0);
        Estimate {
            status,
            method,
            pose,
            orientation: pose.orientation(),
            residual_rms: data.scale,
            relative_residual: 1.0,
            residual_count: data.features(),
            iterations: 0,
            evaluations: 0,
            condition: f64::INFINITY,
            covariance: DMatrix::from_diagonal_element(n, n, f64::INFINITY),
            tangent_basis: [t_theta, t_phi],
        }
    }
}

/// Stateful tracking over a stream of samples: tracks from the last `Ok` estimate, and falls
/// back to global initialization when there is none or tracking fails.
#[derive(Debug, Clone)]
pub struct Tracker {
    localizer: Localizer,
    last: Option<MagnetPose>,
    /// Online self-calibration ([`crate::selfcal`]), if enabled, with its scratch readings.
    selfcal: Option<(SelfCalibration, Vec<f64>)>,
    /// Samples seen, for the self-calibration's clock when no timestamps are given.
    samples: u64,
}

/// The sample rate [`Tracker::update`] assumes for the self-calibration's memory when it is not
/// given timestamps ([`Tracker::update_at`]), Hz.
pub const ASSUMED_SAMPLE_RATE_HZ: f64 = 100.0;

impl Tracker {
    /// A tracker with no prior.
    pub fn new(localizer: Localizer) -> Self {
        Self { localizer, last: None, selfcal: None, samples: 0 }
    }

    /// A tracker that also learns the array's calibration residuals from its fits and removes
    /// them from the readings ([`crate::selfcal`]); the calibration is sized for `setup` (a
    /// sample with another setup is fitted without it).
    pub fn with_self_calibration(localizer: Localizer, config: SelfCalConfig, setup: &MagneticSetup) -> Result<Self> {
        let selfcal = SelfCalibration::new(config, setup)?;
        Ok(Self { localizer, last: None, selfcal: Some((selfcal, Vec::new())), samples: 0 })
    }

    /// The self-calibration, if enabled.
    pub fn self_calibration(&self) -> Option<&SelfCalibration> {
        self.selfcal.as_ref().map(|(s, _)| s)
    }

    /// The last `Ok` pose, if any.
    pub fn last(&self) -> Option<&MagnetPose> {
        self.last.as_ref()
    }

    /// Forgets the prior (the next update initializes globally).
    pub fn reset(&mut self) {
        self.last = None;
    }

    /// The localizer it fits with.
    pub(crate) fn localizer(&self) -> &Localizer {
        &self.localizer
    }

    /// Samples seen (the self-calibration's clock without timestamps).
    pub(crate) fn samples(&self) -> u64 {
        self.samples
    }

    /// Its state as a checkpoint restores it: the prior, the sample count, and the
    /// self-calibration (whose scratch needs nothing: it is rewritten before each use).
    pub(crate) fn restore(
        &mut self,
        last: Option<MagnetPose>,
        samples: u64,
        selfcal: Option<&crate::selfcal::SelfCalState>,
    ) {
        self.last = last;
        self.samples = samples;
        if let (Some((cal, _)), Some(state)) = (self.selfcal.as_mut(), selfcal) {
            cal.restore(state);
        }
    }

    /// Processes one sample. `setup` may differ from one sample to the next (a flexible array).
    /// The self-calibration's clock assumes [`ASSUMED_SAMPLE_RATE_HZ`].
    pub fn update(&mut self, setup: &MagneticSetup, sample: &Sample<'_>) -> Result<Estimate> {
        let t = self.samples as f64 / ASSUMED_SAMPLE_RATE_HZ;
        self.update_at(setup, sample, t)
    }

    /// [`Tracker::update`] without the self-calibration (a sample of another layout): it is
    /// neither applied nor taught.
    pub fn update_uncalibrated(&mut self, setup: &MagneticSetup, sample: &Sample<'_>) -> Result<Estimate> {
        self.samples += 1;
        let estimate = fit(&self.localizer, self.last.as_ref(), setup, sample)?;
        self.last = estimate.is_ok().then_some(estimate.pose);
        Ok(estimate)
    }

    /// [`Tracker::update`] for a sample taken at `time_s` (seconds, non-decreasing; only the
    /// self-calibration's memory uses it).
    pub fn update_at(&mut self, setup: &MagneticSetup, sample: &Sample<'_>, time_s: f64) -> Result<Estimate> {
        self.samples += 1;
        let magnet = self.localizer.config.magnet;
        let fits_setup = |s: &SelfCalibration| s.channel_count() == setup.array().channel_count();
        let estimate = match self.selfcal.as_mut() {
            Some((cal, buffer)) if fits_setup(cal) && sample.readings.len() == setup.array().channel_count() => {
                cal.correct_into(setup, sample, buffer)?;
                let corrected = Sample::with_currents(buffer, sample.currents);
                let estimate = fit(&self.localizer, self.last.as_ref(), setup, &corrected)?;
                cal.observe(setup, &estimate, magnet, self.localizer.config.moment, time_s);
                estimate
            }
            _ => fit(&self.localizer, self.last.as_ref(), setup, sample)?,
        };
        self.last = estimate.is_ok().then_some(estimate.pose);
        Ok(estimate)
    }
}

/// Tracks from `prior` (a global localization if there is none or tracking fails).
fn fit(
    localizer: &Localizer,
    prior: Option<&MagnetPose>,
    setup: &MagneticSetup,
    sample: &Sample<'_>,
) -> Result<Estimate> {
    match prior {
        Some(prior) => {
            let tracked = localizer.track(setup, sample, prior)?;
            if tracked.is_ok() { Ok(tracked) } else { localizer.locate(setup, sample) }
        }
        None => localizer.locate(setup, sample),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use crate::layout::SensorArray;
    use crate::sim::{SimRng, magnet_channel_field};
    use levenberg_marquardt::differentiate_numerically;

    fn check_jacobian(residual: ResidualModel, moment: MomentModel) {
        let array = SensorArray::default_hall_8x8();
        let setup = MagneticSetup::bare(array.clone());
        let truth = MagnetPose {
            position: Vector3::new(0.01, -0.02, 0.05),
            axis: Unit::new_normalize(Vector3::new(0.3, 0.4, 0.8)),
            strength: 0.3,
        };
        let readings = magnet_channel_field(&array, &truth);
        let config = LocalizerConfig::new(Workspace::default_above_grid(), moment).with_residual(residual);
        let localizer = Localizer::new(config).unwrap();
        let data = localizer.prepare(&setup, &Sample::new(&readings)).unwrap();
        let known = match moment {
            MomentModel::Known(s) => Some(s),
            MomentModel::Free => None,
        };
        let mut params = vec![0.012, -0.018, 0.055, 1.4, 0.2];
        if known.is_none() {
            params.push(0.25);
        }
        let mut problem = DipoleFit {
            data: &data,
            chart: chart_centred_on(&Unit::new_normalize(Vector3::new(-0.2, 0.5, 0.7))),
            known_strength: known,
            params: DVector::from_vec(params),
            jacobian_calls: Cell::new(0),
        };
        let numeric = differentiate_numerically(&mut problem).unwrap();
        let analytic = problem.jacobian().unwrap();
        let rel = (&numeric - &analytic).norm() / analytic.norm();
        assert!(rel < 1e-6, "{residual:?} {moment:?}: relative Jacobian error {rel}");
    }

    #[test]
    fn lm_jacobian_matches_numerical_differentiation() {
        for residual in [
            ResidualModel::Raw,
            ResidualModel::SecondDerivative(EdgeHandling::Shifted),
            ResidualModel::WhitenedSecondDerivative(EdgeHandling::InteriorOnly),
        ] {
            check_jacobian(residual, MomentModel::Known(0.3));
            check_jacobian(residual, MomentModel::Free);
        }
    }

    #[test]
    fn noise_free_fits_are_exact_from_any_start() {
        let array = SensorArray::default_hall_8x8();
        let setup = MagneticSetup::bare(array.clone());
        let mut rng = SimRng::new(3);
        let ws = Workspace::default_above_grid();
        for moment in [MomentModel::Known(0.3), MomentModel::Free] {
            let localizer = Localizer::new(LocalizerConfig::new(ws, moment)).unwrap();
            for _ in 0..20 {
                let truth = MagnetPose {
                    position: Vector3::new(
                        rng.range(ws.min.x, ws.max.x),
                        rng.range(ws.min.y, ws.max.y),
                        rng.range(ws.min.z, ws.max.z),
                    ),
                    axis: Unit::new_normalize(rng.unit_vector()),
                    strength: 0.3,
                };
                let readings = magnet_channel_field(&array, &truth);
                let est = localizer.locate(&setup, &Sample::new(&readings)).unwrap();
                assert_eq!(est.status, FitStatus::Ok);
                assert!((est.position() - truth.position).norm() < 1e-7);
                assert!(est.axis().dot(&truth.axis) > 1.0 - 1e-9);
                assert!((est.pose.strength - 0.3).abs() < 1e-6);
                let q = est.orientation * Vector3::z();
                assert!((q - truth.axis.into_inner()).norm() < 1e-6);
                assert!(est.covariance.iter().all(|v| v.is_finite()));
            }
        }
    }
}
