//! Service names under a namespace, and the one clock used for cross-process latency.
//!
//! Every iceoryx2 service of LAMP lives under one namespace (default [`DEFAULT_NAMESPACE`]),
//! so that parallel tests and several daemons never collide. lamp-client and lampd take
//! their names from here and nowhere else.

/// The namespace of a production deployment.
pub const DEFAULT_NAMESPACE: &str = "lamp";

/// Longest namespace accepted, in bytes (iceoryx2 service names are bounded).
pub const MAX_NAMESPACE_BYTES: usize = 128;

/// Why a namespace was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NamespaceError {
    /// The namespace was empty.
    #[error("the namespace is empty")]
    Empty,
    /// The namespace was longer than [`MAX_NAMESPACE_BYTES`].
    #[error("namespace {namespace:?} is {len} bytes, longer than {MAX_NAMESPACE_BYTES}")]
    TooLong {
        /// The namespace given.
        namespace: String,
        /// Its length.
        len: usize,
    },
    /// The namespace held a character other than ASCII letters, digits, `_`, `-`, `.`, `/`.
    #[error("namespace {namespace:?} holds {bad:?}; use ASCII letters, digits, _ - . /")]
    BadCharacter {
        /// The namespace given.
        namespace: String,
        /// The first character refused.
        bad: char,
    },
}

/// The names of every LAMP service under one namespace.
///
/// Publish-subscribe and request-response services are each paired with an event service
/// of the same name (iceoryx2 keeps the two apart by messaging pattern): writers notify it
/// after sending, readers wait on it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServiceNames {
    /// The namespace itself.
    pub namespace: String,
    /// `<ns>/scene`: publish-subscribe `SceneSnapshot`, plus an event service.
    pub scene: String,
    /// `<ns>/predictions`: publish-subscribe `PredictionSet`, plus an event service.
    pub predictions: String,
    /// `<ns>/predict`: request-response `SceneSnapshot -> PredictionSet`, plus an event
    /// service the client notifies after sending a request.
    pub predict: String,
    /// `<ns>/status`: publish-subscribe `DaemonStatus` heartbeat (history 1, no event).
    pub status: String,
}

impl ServiceNames {
    /// The names under `namespace` (no leading or trailing `/`).
    pub fn new(namespace: &str) -> Result<ServiceNames, NamespaceError> {
        if namespace.is_empty() {
            return Err(NamespaceError::Empty);
        }
        if namespace.len() > MAX_NAMESPACE_BYTES {
            return Err(NamespaceError::TooLong {
                namespace: namespace.to_string(),
                len: namespace.len(),
            });
        }
        if let Some(bad) = namespace
            .chars()
            .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.' | '/')))
        {
            return Err(NamespaceError::BadCharacter {
                namespace: namespace.to_string(),
                bad,
            });
        }
        let ns = namespace.trim_matches('/');
        if ns.is_empty() {
            return Err(NamespaceError::Empty);
        }
        Ok(ServiceNames {
            namespace: ns.to_string(),
            scene: format!("{ns}/scene"),
            predictions: format!("{ns}/predictions"),
            predict: format!("{ns}/predict"),
            status: format!("{ns}/status"),
        })
    }
}

/// `CLOCK_MONOTONIC` now, in nanoseconds: the clock of every `*_time_ns` latency field,
/// comparable across processes on one host.
pub fn monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe {
        libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts);
    }
    (ts.tv_sec as u64)
        .wrapping_mul(1_000_000_000)
        .wrapping_add(ts.tv_nsec as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_under_the_namespace() {
        let n = ServiceNames::new("test/ns_1").unwrap();
        assert_eq!(n.scene, "test/ns_1/scene");
        assert_eq!(n.predictions, "test/ns_1/predictions");
        assert_eq!(n.predict, "test/ns_1/predict");
        assert_eq!(n.status, "test/ns_1/status");
        assert_eq!(ServiceNames::new("/lamp/").unwrap().scene, "lamp/scene");
    }

    #[test]
    fn bad_namespaces_are_refused() {
        assert_eq!(ServiceNames::new(""), Err(NamespaceError::Empty));
        assert_eq!(ServiceNames::new("//"), Err(NamespaceError::Empty));
        assert!(matches!(
            ServiceNames::new("a b"),
            Err(NamespaceError::BadCharacter { bad: ' ', .. })
        ));
        assert!(matches!(
            ServiceNames::new(&"x".repeat(200)),
            Err(NamespaceError::TooLong { len: 200, .. })
        ));
    }

    #[test]
    fn monotonic_clock_moves_forward() {
        let a = monotonic_ns();
        let b = monotonic_ns();
        assert!(b >= a);
        assert!(a > 0);
    }
}
