//! One line for an error and its causes, as the binaries print it, and their exit code.
//!
//! The library errors of this workspace name their cause in their own message
//! (`map F: cannot read: No such file`) and also hand it on as `source()`, so that
//! callers can match it. Printing every level of such a chain repeats each cause; this
//! prints each level once, in order, and leaves out a cause whose text the levels
//! above it already hold.

use std::error::Error;

/// The error and its chain of causes on one line, joined by `": "`, with every cause
/// that an earlier level already spelled out left out.
///
/// ```
/// #[derive(Debug, thiserror::Error)]
/// #[error("map {file}: cannot read: {source}")]
/// struct MapError {
///     file: String,
///     source: std::io::Error,
/// }
/// let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
/// let err = MapError { file: "a.json".into(), source: io };
/// assert_eq!(lamp_shared::error_report(&err), "map a.json: cannot read: no such file");
/// ```
pub fn error_report(err: &(dyn Error + 'static)) -> String {
    let mut line = err.to_string();
    let mut cause = err.source();
    while let Some(c) = cause {
        let text = c.to_string();
        if !text.is_empty() && !line.contains(&text) {
            line.push_str(": ");
            line.push_str(&text);
        }
        cause = c.source();
    }
    line
}

/// The exit code of a binary's `main` for the result of its work: success, or the
/// failure code after printing `error: ` and [`error_report`] of the error on stderr.
///
/// ```no_run
/// fn run() -> Result<(), Box<dyn std::error::Error>> {
///     Err("nothing to do".into())
/// }
/// fn main() -> std::process::ExitCode {
///     lamp_shared::exit_code(run())
/// }
/// ```
pub fn exit_code<E: AsRef<dyn Error>>(result: Result<(), E>) -> std::process::ExitCode {
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(err) => {
            eprintln!("error: {}", error_report(err.as_ref()));
            std::process::ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("reading config file {0}")]
    struct Context(&'static str, #[source] std::io::Error);

    #[derive(Debug, thiserror::Error)]
    #[error("data set: {source}")]
    struct Outer {
        source: Context,
    }

    fn io() -> std::io::Error {
        std::io::Error::new(std::io::ErrorKind::NotFound, "no such file")
    }

    #[test]
    fn success_and_failure_give_their_exit_codes() {
        use std::process::ExitCode;
        let ok: Result<(), Box<dyn Error>> = Ok(());
        assert_eq!(exit_code(ok), ExitCode::SUCCESS);
        let failed: Result<(), Box<dyn Error>> = Err("no".into());
        assert_eq!(exit_code(failed), ExitCode::FAILURE);
    }

    #[test]
    fn a_cause_not_in_the_message_is_appended() {
        let err = Context("a.toml", io());
        assert_eq!(
            error_report(&err),
            "reading config file a.toml: no such file"
        );
    }

    #[test]
    fn a_cause_already_in_the_message_is_printed_once() {
        let err = Outer {
            source: Context("a.toml", io()),
        };
        assert_eq!(
            error_report(&err),
            "data set: reading config file a.toml: no such file"
        );
    }
}
