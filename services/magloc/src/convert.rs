//! The wire conversions of this service are `capsule_wire::magnetics`'s (layouts, coils,
//! magnets, solver options, samples in; fits, statuses and covariances out); the checks of a
//! described layout, with their messages naming the field, are `capsule_magnetics::track`'s.
//! Re-exported here for the service's tools and tests.

pub use capsule_magnetics::track::DIFFERENTIATION;
pub use capsule_wire::magnetics::{
    coils_to_proto, covariance_to_wire, fit_status, layout_to_proto, pose_to_proto, rejected_pose,
};
