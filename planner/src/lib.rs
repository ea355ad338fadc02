//! The SALT planner: run-time abstract-state filtering, CEM over whitened skill sequences through
//! the learned abstract dynamics and score model, and MPC evaluation in the maze environments.

pub mod agent;
pub mod bench;
pub mod cem;
pub mod eval;
pub mod eval_run;
pub mod inspect;
pub mod library;
pub mod oracle;
pub mod proposal_dagger;
pub mod replay;
pub mod rollout;
pub mod server;
pub mod skill_basis;
pub mod trial_log;

pub use agent::Agent;
pub use cem::{CemConfig, Execute, Start};
pub use eval::{evaluate, BatchPolicy, BcPolicy, Decision, DecisionNotes, EvalOptions, Method, MethodSummary, PlanCheck, SaltPolicy, TrialRecord};
pub use trial_log::{BasisSettings, EvalSettings, TrialLog};
