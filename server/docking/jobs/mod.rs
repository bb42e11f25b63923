//! The job runner: jobs are persisted (`jobs`, `job_events`), queued, and run one at a time
//! (every job kind here moves the arm). Each step is an event, written to the store and
//! published on the hub at once. Cancel stops the arm at the next control step (the moves
//! here have no pegs in holes, so anywhere on the path is a safe point); e-stop stops it now,
//! fails the running job, and latches until an operator resets it.
//!
//! Job kinds (params are validated at submission, so nothing half-applied is ever queued):
//! - `move`: a guarded move to joint angles — `{"joints_deg":[6]}` or `{"joints_rad":[6]}`.
//!   The path is timed within the arm's limits, checked for collision in the model
//!   (continuous check, the report's "run the proposed motion in kinematic simulation"), the
//!   verdict is published as a `trajectory` message, and only a free path is executed: the
//!   procedures' own guarded move ([`Procedure::move_to_joints`](crate::docking::procedure::Procedure::move_to_joints)),
//!   over the job's [`JobIo`](crate::docking::job_io::JobIo).
//!
//! Its parts: [`spec`] validates a submission into a [`JobSpec`]; [`runner`] runs the queue
//! (one job at a time, each step written and published, the docking procedures on a blocking
//! thread); [`runtime`] holds the cell's controls over its jobs ([`JobControl`]: queue, cancel,
//! abort, withdrawal, e-stop, prompts) and the active camera calibration. The control lease
//! that supervises them is [`crate::docking::lease`].

pub mod runner;
pub mod runtime;
pub mod spec;

pub use runtime::{CancelRefusal, Cancelled, HeldBack, JobControl, JobStop, Withdrawal};
pub use spec::{JobSpec, KINDS, SpecError, validate};
