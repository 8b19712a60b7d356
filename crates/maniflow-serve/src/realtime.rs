//! Real-time chunking over the wire: a request may carry the actions a robot has committed to
//! (`prev_actions`: the rest of the previous chunk from the new observation's time on,
//! `[len, action_dim]` or `[1, len, action_dim]`), how many of them run before the new chunk
//! takes over (`delay`), and how the chunk continues them (`realtime`: `rtc-trained` or
//! `rtc-guided`; by default the first the metadata's `realtime_modes` lists).

use maniflow::policy::{Committed, RealtimeLimits, RealtimeMode};
use maniflow::weights::HostTensor;
use maniflow::Policy;
use rmpv::Value;

use crate::wire::{self, NdArray, WireError};

/// What the served policy accepts of a committed prefix (kept beside the policy so that a
/// request is checked without its lock): the library's [`RealtimeLimits`], which also checks
/// the policy's own callers.
#[derive(Debug, Clone, PartialEq)]
pub struct RealtimeSchema {
    /// The modes, the trained delay and the sizes.
    pub limits: RealtimeLimits,
}

impl RealtimeSchema {
    /// What `policy` accepts.
    pub fn of(policy: &Policy) -> Self {
        Self {
            limits: policy.realtime_limits(),
        }
    }

    /// The metadata entries: `realtime_modes` and `max_delay` (nil when not trained for it).
    pub fn metadata(&self) -> Vec<(Value, Value)> {
        let l = &self.limits;
        vec![
            (
                "realtime_modes".into(),
                Value::Array(l.modes.iter().map(|m| m.name().into()).collect()),
            ),
            (
                "max_delay".into(),
                l.max_delay.map_or(Value::Nil, |d| (d as i64).into()),
            ),
        ]
    }

    /// The committed prefix of `req`, if it carries one (`prev_actions` as `[len, action_dim]`
    /// or `[1, len, action_dim]`, with `delay`), checked by [`RealtimeLimits::check`]: every
    /// problem is an error naming `prev_actions`, `delay` or `realtime`.
    pub fn committed(&self, req: &[(String, Value)]) -> Result<Option<Committed>, WireError> {
        let bad = |key: &str, reason: String| WireError::BadArray {
            key: key.into(),
            reason,
        };
        let actions = wire::get(req, "prev_actions").filter(|v| !v.is_nil());
        let delay = wire::integer(req, "delay")?;
        let (actions, delay) = match (actions, delay) {
            (None, None) => return Ok(None),
            (None, Some(_)) => {
                return Err(bad(
                    "prev_actions",
                    "missing: `delay` says how many of the committed actions run before the \
                     new chunk; send them as prev_actions"
                        .into(),
                ))
            }
            (Some(_), None) => {
                return Err(bad(
                    "delay",
                    "missing: say how many of prev_actions run before the new chunk takes over"
                        .into(),
                ))
            }
            (Some(a), Some(d)) => (a, d),
        };
        let modes = &self.limits.modes;
        if modes.is_empty() {
            return Err(bad(
                "prev_actions",
                "this server's policy supports no real-time mode (metadata `realtime_modes` is \
                 empty): train it with train.realtime, or serve it with --inference burn for \
                 rtc-guided"
                    .into(),
            ));
        }
        let mode = match wire::get(req, "realtime") {
            None | Some(Value::Nil) => modes[0],
            Some(Value::String(s)) => {
                let name = s.as_str().unwrap_or("");
                RealtimeMode::parse(name).ok_or_else(|| {
                    bad(
                        "realtime",
                        format!("`{name}` is not a real-time mode (rtc-trained or rtc-guided)"),
                    )
                })?
            }
            Some(other) => return Err(bad("realtime", format!("expected a string, got {other}"))),
        };
        let arr = NdArray::from_value(actions, "prev_actions")?;
        let sent = arr.shape.clone();
        let shape = match arr.shape[..] {
            [len, d] => vec![1, len, d],
            _ => arr.shape.clone(),
        };
        let committed = Committed {
            actions: HostTensor::new(shape, arr.to_f32("prev_actions")?),
            delay: delay.min(usize::MAX as u64) as usize,
            mode,
        };
        self.limits.check(&committed, 1).map_err(|e| match e {
            maniflow::Error::Config { key, reason } => bad(&key, reason),
            maniflow::Error::Shape { name, expected, .. } => bad(
                &name,
                format!("has shape {sent:?}; expected [len, action_dim] or {expected}"),
            ),
            maniflow::Error::NonFinite { name, reason } => bad(&name, reason),
            other => bad("prev_actions", other.to_string()),
        })?;
        Ok(Some(committed))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn schema(modes: Vec<RealtimeMode>) -> RealtimeSchema {
        RealtimeSchema {
            limits: RealtimeLimits {
                modes,
                max_delay: Some(3),
                chunk_length: 6,
                action_dim: 2,
            },
        }
    }

    fn request(fields: Vec<(&str, Value)>) -> Vec<(String, Value)> {
        fields
            .into_iter()
            .map(|(k, v)| (k.to_string(), v))
            .collect()
    }

    fn err(s: &RealtimeSchema, fields: Vec<(&str, Value)>) -> String {
        s.committed(&request(fields)).unwrap_err().to_string()
    }

    #[test]
    fn a_committed_prefix_is_read_and_checked_field_by_field() {
        let s = schema(vec![RealtimeMode::Trained, RealtimeMode::Guided]);
        let acts = |shape: &[usize], v: f32| {
            let n = shape.iter().product();
            wire::f32_array(shape, &vec![v; n])
        };
        let ok = s
            .committed(&request(vec![
                ("prev_actions", acts(&[4, 2], 0.5)),
                ("delay", 2.into()),
            ]))
            .unwrap()
            .unwrap();
        assert_eq!(ok.actions.shape, vec![1, 4, 2]);
        assert_eq!((ok.delay, ok.mode), (2, RealtimeMode::Trained));
        let guided = s
            .committed(&request(vec![
                ("prev_actions", acts(&[1, 4, 2], 0.5)),
                ("delay", 3.into()),
                ("realtime", "rtc-guided".into()),
            ]))
            .unwrap()
            .unwrap();
        assert_eq!(guided.mode, RealtimeMode::Guided);
        assert!(s.committed(&request(vec![])).unwrap().is_none());

        let e = err(
            &s,
            vec![("prev_actions", acts(&[7, 2], 0.0)), ("delay", 1.into())],
        );
        assert!(e.contains("prev_actions") && e.contains("1..=6"), "{e}");
        let e = err(
            &s,
            vec![("prev_actions", acts(&[4, 3], 0.0)), ("delay", 1.into())],
        );
        assert!(
            e.contains("prev_actions") && e.contains("[1, 1..=6, 2]"),
            "{e}"
        );
        let e = err(
            &s,
            vec![
                ("prev_actions", acts(&[4, 2], f32::NAN)),
                ("delay", 1.into()),
            ],
        );
        assert!(e.contains("prev_actions") && e.contains("NaN"), "{e}");
        let e = err(
            &s,
            vec![("prev_actions", acts(&[4, 2], 0.0)), ("delay", 4.into())],
        );
        assert!(e.contains("delay") && e.contains("max_delay"), "{e}");
        let e = err(
            &s,
            vec![("prev_actions", acts(&[2, 2], 0.0)), ("delay", 3.into())],
        );
        assert!(
            e.contains("delay") && e.contains("2 committed actions"),
            "{e}"
        );
        let e = err(&s, vec![("delay", 1.into())]);
        assert!(e.contains("prev_actions") && e.contains("missing"), "{e}");
        let e = err(&s, vec![("prev_actions", acts(&[4, 2], 0.0))]);
        assert!(e.contains("delay") && e.contains("missing"), "{e}");
        let e = err(
            &s,
            vec![
                ("prev_actions", acts(&[4, 2], 0.0)),
                ("delay", 1.into()),
                ("realtime", "telepathy".into()),
            ],
        );
        assert!(e.contains("realtime") && e.contains("telepathy"), "{e}");
        // A mode the policy does not list.
        let trained_only = schema(vec![RealtimeMode::Trained]);
        let e = err(
            &trained_only,
            vec![
                ("prev_actions", acts(&[4, 2], 0.0)),
                ("delay", 1.into()),
                ("realtime", "rtc-guided".into()),
            ],
        );
        assert!(e.contains("realtime") && e.contains("[rtc-trained]"), "{e}");
        let untrained = schema(vec![]);
        let e = err(
            &untrained,
            vec![("prev_actions", acts(&[4, 2], 0.0)), ("delay", 1.into())],
        );
        assert!(e.contains("supports no real-time mode"), "{e}");
    }
}
