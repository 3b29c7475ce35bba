//! Running one test of the current test binary in a child process with a limited address
//! space (`RLIMIT_AS`), for hostile-input tests: an allocation a file talks the reader into
//! fails there instead of being quietly overcommitted, and Rust's allocation-failure handler
//! aborts the process. The parent sees that as a signal, never as a passing test.

use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::process::{Command, ExitStatus};

/// 4 GiB: far above what loading the golden tiny network needs (tens of megabytes beside the
/// binary itself), far below what a claimed 2³¹-element tensor would take.
pub const FOUR_GIB: u64 = 4 << 30;

/// What the child did.
#[derive(Debug)]
pub struct LimitedRun {
    pub test: String,
    pub status: ExitStatus,
    pub stdout: String,
    pub stderr: String,
}

impl LimitedRun {
    /// The signal that ended the child, if one did (`SIGABRT` after a failed allocation).
    pub fn signal(&self) -> Option<i32> {
        self.status.signal()
    }

    /// Panics unless the child exited normally with its one test run and passed.
    pub fn assert_passed(&self) {
        assert!(
            self.status.success() && self.stdout.contains("1 passed"),
            "`{}` under the address limit: {} (signal {:?})\n--- stdout\n{}\n--- stderr\n{}",
            self.test,
            self.status,
            self.signal(),
            self.stdout,
            self.stderr
        );
    }
}

/// Runs the test named exactly `test` (marked `#[ignore]`, so that only this runs it) of the
/// current test binary, in a child process whose address space is limited to `limit` bytes.
pub fn run_under_address_limit(test: &str, limit: u64) -> LimitedRun {
    let exe = std::env::current_exe().expect("the test binary's path");
    let mut command = Command::new(exe);
    command.args([
        test,
        "--exact",
        "--ignored",
        "--test-threads=1",
        "--nocapture",
    ]);
    limit_address_space(&mut command, limit);
    let output = command.output().expect("the child test process starts");
    LimitedRun {
        test: test.to_owned(),
        status: output.status,
        stdout: String::from_utf8_lossy(&output.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&output.stderr).into_owned(),
    }
}

/// Makes the child `command` starts run with its address space limited to `limit` bytes (for
/// running the `ereformer` binary on hostile files).
pub fn limit_address_space(command: &mut Command, limit: u64) -> &mut Command {
    // SAFETY: the closure runs in the forked child before exec and calls only `setrlimit`,
    // which is async-signal-safe; it touches no memory shared with the parent.
    unsafe {
        command.pre_exec(move || {
            let rlimit = libc::rlimit {
                rlim_cur: limit as libc::rlim_t,
                rlim_max: limit as libc::rlim_t,
            };
            if libc::setrlimit(libc::RLIMIT_AS, &rlimit) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            Ok(())
        })
    }
}
