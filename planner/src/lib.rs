//! The SALT planner: run-time abstract-state filtering, CEM over whitened skill sequences through
//! the learned abstract dynamics and score model, and MPC evaluation in the maze environments.

pub mod agent;
pub mod bc_policy;
pub mod bench;
pub mod cem;
pub mod eval;
pub mod eval_run;
pub mod inspect;
pub mod library;
pub mod oposm;
pub mod oracle;
pub mod plan_check;
pub mod proposal_dagger;
pub mod replay;
pub mod rollout;
pub mod salt_policy;
pub mod server;
pub mod skill_basis;
pub mod skill_geometry;
pub mod trial_log;

pub use agent::Agent;
pub use bc_policy::BcPolicy;
pub use cem::{CemConfig, Execute, Start};
pub use eval::{evaluate, BatchPolicy, EvalOptions, Method, MethodSummary, TrialRecord};
pub use plan_check::{Decision, DecisionNotes, PlanCheck};
pub use salt_policy::SaltPolicy;
pub use trial_log::{BasisSettings, EvalSettings, TrialLog};
