//! What a command says to its user, without `println!`'s panic when the other end has gone.
//!
//! `println!` and `eprintln!` panic when a write fails, and the usual failure is a pipe whose
//! reader has stopped: `ereformer eval … --json | head` or `ereformer train … 2>&1 | head`.
//! Results on stdout are written with [`outln!`] / [`out!`], which return the write's error,
//! so a command's `?` carries it to `main`; `main` ends quietly and successfully on a closed
//! pipe (the reader took what it wanted; everything the command writes to files is finished
//! by then) and reports any other failure (a full disk behind a redirect) as an error.
//! Progress and warnings on stderr go through [`note!`], which drops a message it cannot
//! write: a training run or an inference must not stop because nobody reads its log.

/// `println!` to stdout, returning `std::io::Result<()>` instead of panicking.
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*)
    }};
}

/// `print!` to stdout, returning `std::io::Result<()>` instead of panicking.
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout().lock(), $($arg)*)
    }};
}

/// `eprintln!` that drops what it cannot write instead of panicking.
macro_rules! note {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr().lock(), $($arg)*);
    }};
}

/// Whether the failure is a write to a pipe that its reader has closed.
pub fn is_closed_pipe(err: &anyhow::Error) -> bool {
    err.chain().any(|cause| {
        cause
            .downcast_ref::<std::io::Error>()
            .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

#[cfg(test)]
mod tests {
    use super::is_closed_pipe;
    use anyhow::Context;

    #[test]
    fn a_closed_pipe_is_told_from_other_write_failures() {
        let pipe = std::io::Error::new(std::io::ErrorKind::BrokenPipe, "broken pipe");
        let err = Err::<(), _>(pipe)
            .context("writing the metrics")
            .unwrap_err();
        assert!(is_closed_pipe(&err));
        let full = std::io::Error::new(std::io::ErrorKind::StorageFull, "no space left");
        assert!(!is_closed_pipe(&anyhow::Error::new(full)));
        assert!(!is_closed_pipe(&anyhow::anyhow!("broken pipe")));
    }
}
