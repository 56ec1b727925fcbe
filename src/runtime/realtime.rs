//! `[runtime] realtime_priority`: the control loop on SCHED_FIFO with its memory locked.
//!
//! Owns: asking the kernel, once at start-up and before any thread is spawned (threads
//! spawned later, the tlog writer included, inherit the policy), for SCHED_FIFO at the
//! configured priority and for `mlockall(MCL_CURRENT | MCL_FUTURE)` (no page fault on the
//! control path). Must never: fail the run — refused (not root, no CAP_SYS_NICE /
//! CAP_IPC_LOCK, no rtprio / memlock limit) is a warning and the run goes on at normal
//! priority.

/// What the kernel granted.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Granted {
    pub fifo: Result<(), String>,
    pub mlock: Result<(), String>,
}

/// Applies `priority` (1–99) to the calling thread, and locks memory.
pub fn apply(priority: u8) -> Granted {
    apply_impl(priority)
}

#[cfg(target_os = "linux")]
fn apply_impl(priority: u8) -> Granted {
    let err = || std::io::Error::last_os_error().to_string();
    let param = libc::sched_param { sched_priority: i32::from(priority) };
    // SAFETY: plain syscalls on this thread (pid 0) with a valid, initialised argument.
    let fifo = if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 { Ok(()) } else { Err(err()) };
    let mlock = if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 { Ok(()) } else { Err(err()) };
    Granted { fifo, mlock }
}

#[cfg(not(target_os = "linux"))]
fn apply_impl(_priority: u8) -> Granted {
    let no = || Err("only on Linux".to_owned());
    Granted { fifo: no(), mlock: no() }
}

/// Applies `priority` and logs what was and was not granted (0: nothing to do).
pub fn apply_and_log(priority: u8) {
    if priority == 0 {
        return;
    }
    let g = apply(priority);
    match &g.fifo {
        Ok(()) => tracing::info!("real-time: SCHED_FIFO priority {priority}"),
        Err(e) => tracing::warn!(
            "real-time: SCHED_FIFO {priority} refused ({e}); running at normal priority. Run as root, give the \
             binary CAP_SYS_NICE (setcap cap_sys_nice,cap_ipc_lock+ep), or set LimitRTPRIO in the systemd unit \
             (deploy/boxtrack.service)"
        ),
    }
    match &g.mlock {
        Ok(()) => tracing::info!("real-time: memory locked (mlockall)"),
        Err(e) => tracing::warn!("real-time: mlockall refused ({e}); pages may fault in on the control path (LimitMEMLOCK=infinity in the unit)"),
    }
}
