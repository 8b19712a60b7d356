//! Generative side of the policy: time samplers, the ManiFlow consistency flow objective and the
//! Euler ODE sampler (SPEC section 2). Independent of the observation encoder: objectives see
//! only context tokens and a velocity network.

pub mod objective;
pub mod regression;
pub mod sampling;
pub mod time_sampler;

pub use objective::{ConsistencyFlowObjective, LossParts};
pub use regression::RegressionObjective;
pub use sampling::euler_sample;
pub use time_sampler::TimeSampler;
