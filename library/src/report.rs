//! Errors as one line for a person: each cause said once.
//!
//! Our error types name their cause in their own message ("{path}: {source}")
//! and also expose it as `source()`, so printing the whole chain (anyhow's
//! `{:#}`) would say "Not a directory (os error 20): Not a directory (os
//! error 20)". A cause already ending the message before it is skipped.

use std::error::Error;

/// The messages of an error's chain (the error first), joined by ": ",
/// without a cause the message before it already ends with.
pub fn one_line<'a>(chain: impl IntoIterator<Item = &'a (dyn Error + 'static)>) -> String {
    let mut out = String::new();
    for e in chain {
        let m = e.to_string();
        if out.is_empty() {
            out = m;
        } else if !out.ends_with(&m) {
            out.push_str(": ");
            out.push_str(&m);
        }
    }
    out
}

/// [`one_line`] of a typed error and its sources, for callers without
/// anyhow (the Python package, library code).
pub fn error_line(e: &(dyn Error + 'static)) -> String {
    let mut chain = Vec::new();
    let mut next = Some(e);
    while let Some(e) = next {
        chain.push(e);
        next = e.source();
    }
    one_line(chain)
}

/// `why` without the input's own name before it: most errors name their
/// file first ("{path}: ..."), and a line that names the input already
/// would say it twice.
pub fn cause<'a>(input: &str, why: &'a str) -> &'a str {
    why.strip_prefix(input)
        .and_then(|rest| rest.strip_prefix(": "))
        .unwrap_or(why)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    #[error("{path}: {source}")]
    struct Io {
        path: String,
        #[source]
        source: std::io::Error,
    }

    #[derive(Debug, thiserror::Error)]
    #[error("reading the library")]
    struct Context(#[source] Io);

    #[test]
    fn each_cause_is_said_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotADirectory, "Not a directory");
        let e = Context(Io {
            path: "/etc/passwd/lib".into(),
            source: io,
        });
        assert_eq!(
            one_line(std::iter::successors(Some(&e as &(dyn Error + 'static)), |e| {
                (*e).source()
            })),
            "reading the library: /etc/passwd/lib: Not a directory"
        );
    }

    #[test]
    fn a_failure_names_its_input_once() {
        let why = "cut.db3: a rosbag2 storage file that cannot be read (file is not a database)";
        assert_eq!(
            cause("cut.db3", why),
            "a rosbag2 storage file that cannot be read (file is not a database)"
        );
        assert_eq!(cause("a.mcap", "no task name"), "no task name");
        // A path that only begins like the input's is not the input.
        assert_eq!(cause("a.mcap", "a.mcap.bak: gone"), "a.mcap.bak: gone");
    }
}
