//! What the runtime does when a device fails on its own (its line lost, a fault it reported;
//! [`crate::drivers::DeviceFault`]): the driver has failed the device call waiting, so the job
//! running fails with the device's reason; here the e-stop latches (the arm stopped, nothing
//! moves until an operator has looked and reset it) and the fault is audited. A job never
//! resumes by itself, whether the device comes back or not.

use std::sync::Arc;

use tokio::sync::broadcast::error::RecvError;

use super::Runtime;
use crate::store::audit::{Actor, AuditEntry};
use crate::store::audit_queue::AuditQueue;

/// Watches the hardware's fault channel until the runtime's hardware is gone.
pub fn spawn_fault_watcher(
    runtime: Arc<Runtime>,
    audit: AuditQueue,
) -> tokio::task::JoinHandle<()> {
    let mut faults = runtime.hardware.faults.subscribe();
    tokio::spawn(async move {
        loop {
            let fault = match faults.recv().await {
                Ok(f) => f,
                Err(RecvError::Lagged(n)) => {
                    tracing::error!(
                        missed = n,
                        "device faults came faster than they were handled"
                    );
                    continue;
                }
                Err(RecvError::Closed) => return,
            };
            // The job running when the driver saw the fault: by the time this task runs, the
            // failed device call may have ended it.
            let running_job = runtime.job_running_at(fault.at);
            let was_latched = runtime.estopped_by().is_some();
            if !was_latched {
                runtime.estop(&format!("the {} ({})", fault.device, fault.reason));
            }
            tracing::error!(device = fault.device, reason = %fault.reason, running_job, "device fault: e-stop latched");
            audit.push(&AuditEntry {
                actor: &Actor::system(),
                action: "device.fault",
                target: Some(fault.device),
                outcome: "error",
                details: serde_json::json!({
                    "reason": fault.reason,
                    "running_job": running_job,
                    "estop_was_latched": was_latched,
                }),
            });
        }
    })
}
