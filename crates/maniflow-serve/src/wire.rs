//! The openpi wire format: msgpack maps whose numpy arrays are 4-entry maps with *bin* keys
//! `{b"__ndarray__": true, b"data": <bytes>, b"dtype": "<f4", b"shape": [...]}` and numpy scalars
//! `{b"__npgeneric__": true, b"data": v, b"dtype": "<f8"}`.

use rmpv::Value;

/// A wire-format problem, with the offending key.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WireError {
    /// Not a msgpack document.
    #[error("request is not valid msgpack: {0}")]
    NotMsgpack(String),
    /// The top level is not a map with string keys.
    #[error("request must be a msgpack map with string keys")]
    NotAMap,
    /// A required key is missing.
    #[error("missing key `{0}`")]
    Missing(String),
    /// An array is malformed or has an unsupported dtype.
    #[error("`{key}`: {reason}")]
    BadArray {
        /// Key of the array.
        key: String,
        /// What is wrong.
        reason: String,
    },
}

/// What a request may carry beside the observation: openpi-style per-request settings.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RequestOptions {
    /// `num_steps`: sampling steps for this request (the server's default otherwise).
    pub num_steps: Option<usize>,
    /// `seed`: the seed of this request's noise (the connection's own sequence otherwise).
    pub seed: Option<u64>,
    /// `timestamp`: any number the client sends (e.g. when it took the observation), echoed in
    /// the reply so that it can measure observation-to-action latency.
    pub timestamp: Option<f64>,
    /// `full_chunk`: reply with the whole chunk from the observation's time on (metadata
    /// `chunk_length` actions), not only the executed ones: what a client that keeps moving
    /// while the policy computes needs.
    pub full_chunk: bool,
}

/// A non-negative integer under `key`: a msgpack integer or a numpy integer scalar.
pub(crate) fn integer(req: &[(String, Value)], key: &str) -> Result<Option<u64>, WireError> {
    let bad = |reason: String| WireError::BadArray {
        key: key.into(),
        reason,
    };
    let v = match get(req, key) {
        None | Some(Value::Nil) => return Ok(None),
        Some(Value::Map(m)) if field(m, "__npgeneric__").is_some() => field(m, "data"),
        Some(v) => Some(v),
    };
    match v {
        Some(Value::Integer(i)) => i
            .as_u64()
            .map(Some)
            .ok_or_else(|| bad(format!("{i} is negative; expected an integer >= 0"))),
        Some(other) => Err(bad(format!("expected an integer, got {}", kind(other)))),
        None => Err(bad("numpy scalar without data".into())),
    }
}

/// The per-request settings of `req` (see [`RequestOptions`]); a value of the wrong type or a
/// non-finite timestamp is an error naming the key. (A committed prefix is read by
/// [`crate::realtime::RealtimeSchema::committed`].)
pub fn options(req: &[(String, Value)]) -> Result<RequestOptions, WireError> {
    let timestamp = match get(req, "timestamp") {
        None | Some(Value::Nil) => None,
        Some(v) => {
            let x = match v {
                Value::Map(m) if field(m, "__npgeneric__").is_some() => field(m, "data"),
                v => Some(v),
            }
            .and_then(|d| d.as_f64().or_else(|| d.as_i64().map(|i| i as f64)))
            .filter(|x| x.is_finite())
            .ok_or_else(|| WireError::BadArray {
                key: "timestamp".into(),
                reason: format!("expected a finite number, got {}", kind(v)),
            })?;
            Some(x)
        }
    };
    let full_chunk = match get(req, "full_chunk") {
        None | Some(Value::Nil) => false,
        Some(Value::Boolean(b)) => *b,
        Some(other) => {
            return Err(WireError::BadArray {
                key: "full_chunk".into(),
                reason: format!("expected a boolean, got {}", kind(other)),
            })
        }
    };
    Ok(RequestOptions {
        full_chunk,
        num_steps: integer(req, "num_steps")?.map(|n| n.min(usize::MAX as u64) as usize),
        seed: integer(req, "seed")?,
        timestamp,
    })
}

/// Longest instruction accepted in a request, in bytes (the text encoder cuts long ones to its
/// token limit anyway; this bounds the work before it).
pub const MAX_PROMPT_BYTES: usize = 4096;

/// The openpi `prompt` of a request (a UTF-8 string, as openpi clients send it), if present.
pub fn prompt(req: &[(String, Value)]) -> Result<Option<String>, WireError> {
    let bad = |reason: String| WireError::BadArray {
        key: "prompt".into(),
        reason,
    };
    match get(req, "prompt") {
        None | Some(Value::Nil) => Ok(None),
        Some(Value::String(s)) => match s.as_str() {
            Some(t) if t.len() > MAX_PROMPT_BYTES => Err(bad(format!(
                "{} bytes; at most {MAX_PROMPT_BYTES}",
                t.len()
            ))),
            Some(t) if t.trim().is_empty() => Err(bad("is empty".into())),
            Some(t) => Ok(Some(t.to_string())),
            None => Err(bad("is not valid UTF-8".into())),
        },
        Some(other) => Err(bad(format!("must be a string, got {}", kind(other)))),
    }
}

/// A numpy array received on the wire, borrowing the bytes of the decoded request.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray<'a> {
    /// numpy dtype string, e.g. `<f4`.
    pub dtype: String,
    /// Shape.
    pub shape: Vec<usize>,
    /// Raw C-order bytes (owned only for plain msgpack numbers and lists).
    pub data: std::borrow::Cow<'a, [u8]>,
}

fn key_is(k: &Value, name: &str) -> bool {
    match k {
        Value::Binary(b) => b.as_slice() == name.as_bytes(),
        Value::String(s) => s.as_str() == Some(name),
        _ => false,
    }
}

fn field<'a>(map: &'a [(Value, Value)], name: &str) -> Option<&'a Value> {
    map.iter().find(|(k, _)| key_is(k, name)).map(|(_, v)| v)
}

impl<'a> NdArray<'a> {
    /// Reads an encoded array or numpy scalar (`key` is used in errors). Plain msgpack numbers
    /// and lists of numbers are accepted too.
    pub fn from_value(v: &'a Value, key: &str) -> Result<Self, WireError> {
        let bad = |reason: String| WireError::BadArray {
            key: key.to_string(),
            reason,
        };
        match v {
            Value::Map(m) if field(m, "__ndarray__").is_some() => {
                let dtype = field(m, "dtype")
                    .and_then(|d| d.as_str())
                    .ok_or_else(|| bad("array without a string dtype".into()))?
                    .to_string();
                let data = match field(m, "data") {
                    Some(Value::Binary(b)) => std::borrow::Cow::Borrowed(b.as_slice()),
                    _ => return Err(bad("array without bin data".into())),
                };
                let shape = match field(m, "shape") {
                    Some(Value::Array(a)) => a
                        .iter()
                        .map(|d| d.as_u64().map(|d| d as usize))
                        .collect::<Option<Vec<_>>>()
                        .ok_or_else(|| bad("shape must be non-negative integers".into()))?,
                    _ => return Err(bad("array without a shape".into())),
                };
                let arr = Self { dtype, shape, data };
                let itemsize = arr.itemsize().map_err(|_| {
                    bad(format!(
                        "unsupported dtype `{}` (expected a float, int, uint or bool dtype)",
                        arr.dtype
                    ))
                })?;
                // Checked: a shape whose product overflows must not pass the byte check.
                let bytes = arr
                    .shape
                    .iter()
                    .try_fold(itemsize, |acc, &d| acc.checked_mul(d));
                if bytes != Some(arr.data.len()) {
                    return Err(bad(format!(
                        "{} bytes do not hold shape {:?} of {}",
                        arr.data.len(),
                        arr.shape,
                        arr.dtype
                    )));
                }
                Ok(arr)
            }
            Value::Map(m) if field(m, "__npgeneric__").is_some() => {
                let x = field(m, "data")
                    .and_then(|d| d.as_f64().or_else(|| d.as_i64().map(|i| i as f64)))
                    .ok_or_else(|| bad("numpy scalar without numeric data".into()))?;
                Ok(Self {
                    dtype: "<f8".into(),
                    shape: vec![],
                    data: x.to_le_bytes().to_vec().into(),
                })
            }
            Value::Array(items) => {
                let vals: Vec<f64> = items
                    .iter()
                    .map(|x| x.as_f64().or_else(|| x.as_i64().map(|i| i as f64)))
                    .collect::<Option<_>>()
                    .ok_or_else(|| bad("list must hold numbers".into()))?;
                Ok(Self {
                    dtype: "<f8".into(),
                    shape: vec![vals.len()],
                    data: vals
                        .iter()
                        .flat_map(|v| v.to_le_bytes())
                        .collect::<Vec<u8>>()
                        .into(),
                })
            }
            other => Err(bad(format!("expected a numpy array, got {}", kind(other)))),
        }
    }

    fn itemsize(&self) -> Result<usize, WireError> {
        let bad = || WireError::BadArray {
            key: String::new(),
            reason: format!("unsupported dtype `{}`", self.dtype),
        };
        let code = self.dtype.trim_start_matches(['<', '>', '|', '=']);
        let size: usize = code.get(1..).and_then(|s| s.parse().ok()).ok_or_else(bad)?;
        match code.chars().next() {
            Some('f') if matches!(size, 2 | 4 | 8) => Ok(size),
            Some('i' | 'u') if matches!(size, 1 | 2 | 4 | 8) => Ok(size),
            Some('b') if size == 1 => Ok(1),
            _ => Err(bad()),
        }
    }

    /// The values as f32 (every numeric dtype numpy clients send).
    pub fn to_f32(&self, key: &str) -> Result<Vec<f32>, WireError> {
        let size = self.itemsize().map_err(|_| WireError::BadArray {
            key: key.to_string(),
            reason: format!("unsupported dtype `{}`", self.dtype),
        })?;
        let big = self.dtype.starts_with('>');
        let code = self
            .dtype
            .trim_start_matches(['<', '>', '|', '='])
            .chars()
            .next()
            .unwrap_or('?');
        let word = |c: &[u8]| -> u64 {
            let mut b = [0u8; 8];
            if big {
                for (i, x) in c.iter().rev().enumerate() {
                    b[i] = *x;
                }
            } else {
                b[..c.len()].copy_from_slice(c);
            }
            u64::from_le_bytes(b)
        };
        Ok(self
            .data
            .chunks_exact(size)
            .map(|c| {
                let w = word(c);
                match (code, size) {
                    ('f', 4) => f32::from_bits(w as u32),
                    ('f', 8) => f64::from_bits(w) as f32,
                    ('f', 2) => maniflow::weights::half_to_f32(w as u16),
                    ('i', 1) => w as u8 as i8 as f32,
                    ('i', 2) => w as u16 as i16 as f32,
                    ('i', 4) => w as u32 as i32 as f32,
                    ('i', 8) => w as i64 as f32,
                    ('u' | 'b', _) => w as f32,
                    _ => f32::NAN,
                }
            })
            .collect())
    }
}

fn kind(v: &Value) -> &'static str {
    match v {
        Value::Nil => "nil",
        Value::Boolean(_) => "a boolean",
        Value::Integer(_) | Value::F32(_) | Value::F64(_) => "a number",
        Value::String(_) => "a string",
        Value::Binary(_) => "bytes",
        Value::Array(_) => "a list",
        Value::Map(_) => "a map",
        Value::Ext(..) => "an extension",
    }
}

/// Encodes a float32 array the way numpy clients decode it.
pub fn f32_array(shape: &[usize], data: &[f32]) -> Value {
    Value::Map(vec![
        (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
        (
            Value::Binary(b"data".to_vec()),
            Value::Binary(data.iter().flat_map(|v| v.to_le_bytes()).collect()),
        ),
        (Value::Binary(b"dtype".to_vec()), Value::from("<f4")),
        (
            Value::Binary(b"shape".to_vec()),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

/// Most msgpack values in one request. A decoded value costs about 40 bytes whatever its size
/// on the wire, so a frame of one-byte integers would cost 40x its size; numpy arrays are one
/// value each, and a real request holds a few dozen.
pub const MAX_VALUES: usize = 1 << 20;

/// Walks the msgpack structure of `bytes` without decoding it: refuses more than `max_values`
/// values, or containers that declare more values than the bytes could hold, before anything is
/// allocated.
pub fn check_value_count(bytes: &[u8], max_values: usize) -> Result<(), WireError> {
    let bad = |m: String| WireError::NotMsgpack(m);
    let (mut pos, mut pending, mut seen) = (0usize, 1usize, 0usize);
    let be = |b: &[u8]| b.iter().fold(0usize, |acc, &x| (acc << 8) | x as usize);
    while pending > 0 {
        pending -= 1;
        seen += 1;
        if seen > max_values {
            return Err(bad(format!(
                "more than {max_values} msgpack values; send large data as numpy arrays"
            )));
        }
        let Some(&m) = bytes.get(pos) else {
            return Err(bad("truncated".into()));
        };
        pos += 1;
        // (bytes of a length field, bytes of payload, values contained, extra type byte)
        let take = |pos: &mut usize, n: usize| -> Result<usize, WireError> {
            let field = bytes
                .get(*pos..*pos + n)
                .ok_or_else(|| bad("truncated".into()))?;
            *pos += n;
            Ok(be(field))
        };
        let (payload, children) = match m {
            0x00..=0x7f | 0xe0..=0xff | 0xc0 | 0xc2 | 0xc3 => (0, 0),
            0x80..=0x8f => (0, 2 * (m & 0x0f) as usize),
            0x90..=0x9f => (0, (m & 0x0f) as usize),
            0xa0..=0xbf => ((m & 0x1f) as usize, 0),
            0xc4 | 0xd9 => (take(&mut pos, 1)?, 0),
            0xc5 | 0xda => (take(&mut pos, 2)?, 0),
            0xc6 | 0xdb => (take(&mut pos, 4)?, 0),
            0xc7 => (take(&mut pos, 1)? + 1, 0),
            0xc8 => (take(&mut pos, 2)? + 1, 0),
            0xc9 => (take(&mut pos, 4)? + 1, 0),
            0xca => (4, 0),
            0xcb => (8, 0),
            0xcc | 0xd0 => (1, 0),
            0xcd | 0xd1 => (2, 0),
            0xce | 0xd2 => (4, 0),
            0xcf | 0xd3 => (8, 0),
            0xd4 => (2, 0),
            0xd5 => (3, 0),
            0xd6 => (5, 0),
            0xd7 => (9, 0),
            0xd8 => (17, 0),
            0xdc => (0, take(&mut pos, 2)?),
            0xdd => (0, take(&mut pos, 4)?),
            0xde => (0, 2 * take(&mut pos, 2)?),
            0xdf => (0, 2 * take(&mut pos, 4)?),
            0xc1 => return Err(bad("reserved marker 0xc1".into())),
        };
        pos = pos
            .checked_add(payload)
            .filter(|&p| p <= bytes.len())
            .ok_or_else(|| bad("truncated".into()))?;
        pending = pending.saturating_add(children);
        if pending > bytes.len() - pos {
            return Err(bad(format!(
                "declares {pending} more values than its {} remaining bytes can hold",
                bytes.len() - pos
            )));
        }
    }
    Ok(())
}

/// Parses a request: a msgpack map with string keys.
pub fn parse_request(bytes: &[u8]) -> Result<Vec<(String, Value)>, WireError> {
    check_value_count(bytes, MAX_VALUES)?;
    let mut rd = bytes;
    let v = rmpv::decode::read_value(&mut rd).map_err(|e| WireError::NotMsgpack(e.to_string()))?;
    if !rd.is_empty() {
        return Err(WireError::NotMsgpack(format!(
            "{} trailing bytes after the first value",
            rd.len()
        )));
    }
    match v {
        Value::Map(m) => m
            .into_iter()
            .map(|(k, v)| {
                k.as_str()
                    .map(|s| (s.to_string(), v))
                    .ok_or(WireError::NotAMap)
            })
            .collect(),
        _ => Err(WireError::NotAMap),
    }
}

/// The value of `key` in a parsed request.
pub fn get<'a>(req: &'a [(String, Value)], key: &str) -> Option<&'a Value> {
    req.iter().find(|(k, _)| k == key).map(|(_, v)| v)
}

/// Serialises a value to msgpack bytes.
pub fn pack(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    rmpv::encode::write_value(&mut out, v).expect("writing to a Vec cannot fail");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn nd(dtype: &str, shape: &[u64], data: Vec<u8>) -> Value {
        Value::Map(vec![
            (Value::Binary(b"__ndarray__".to_vec()), Value::Boolean(true)),
            (Value::Binary(b"data".to_vec()), Value::Binary(data)),
            (Value::Binary(b"dtype".to_vec()), Value::from(dtype)),
            (
                Value::Binary(b"shape".to_vec()),
                Value::Array(shape.iter().map(|&d| Value::from(d)).collect()),
            ),
        ])
    }

    #[test]
    fn every_client_dtype_decodes() {
        let cases: Vec<(&str, Vec<u8>, Vec<f32>)> = vec![
            (
                "<f4",
                [1.5f32, -2.0]
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
                vec![1.5, -2.0],
            ),
            (
                "<f8",
                [1.5f64, -2.0]
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
                vec![1.5, -2.0],
            ),
            (
                ">f8",
                [1.5f64, -2.0]
                    .iter()
                    .flat_map(|v| v.to_be_bytes())
                    .collect(),
                vec![1.5, -2.0],
            ),
            ("<f2", vec![0x00, 0x3c, 0x00, 0xc0], vec![1.0, -2.0]),
            ("|u1", vec![7, 255], vec![7.0, 255.0]),
            ("|i1", vec![0xff, 3], vec![-1.0, 3.0]),
            (
                "<i4",
                [-3i32, 9].iter().flat_map(|v| v.to_le_bytes()).collect(),
                vec![-3.0, 9.0],
            ),
            (
                "<i8",
                [-3i64, 9].iter().flat_map(|v| v.to_le_bytes()).collect(),
                vec![-3.0, 9.0],
            ),
            (
                "<u2",
                [3u16, 9].iter().flat_map(|v| v.to_le_bytes()).collect(),
                vec![3.0, 9.0],
            ),
            ("|b1", vec![1, 0], vec![1.0, 0.0]),
        ];
        for (dtype, data, want) in cases {
            let value = nd(dtype, &[2], data);
            let arr = NdArray::from_value(&value, "x").unwrap();
            assert_eq!(arr.to_f32("x").unwrap(), want, "{dtype}");
        }
    }

    #[test]
    fn overflowing_shapes_and_bad_dtypes_are_refused_with_the_key() {
        // 2^33 x 2^31 x 4 bytes wraps to 0 in usize arithmetic: it must not pass as an empty array.
        let e = NdArray::from_value(&nd("<f4", &[1 << 33, 1 << 31], vec![]), "point_cloud")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("point_cloud") && e.contains("do not hold"),
            "{e}"
        );
        let e = NdArray::from_value(&nd("<c8", &[1], vec![0; 8]), "agent_pos")
            .unwrap_err()
            .to_string();
        assert!(e.contains("`agent_pos`") && e.contains("<c8"), "{e}");
    }

    #[test]
    fn value_counts_are_checked_before_decoding() {
        let req = pack(&Value::Map(vec![
            ("agent_pos".into(), Value::Array(vec![Value::from(1); 10])),
            ("x".into(), f32_array(&[2], &[1.0, 2.0])),
        ]));
        // 1 map + 2 keys + 1 list + 10 numbers + the array's 4 keys and 4 values and 1 shape
        // element, and its map: 24 values.
        assert!(check_value_count(&req, 24).is_ok());
        let e = check_value_count(&req, 23).unwrap_err().to_string();
        assert!(e.contains("more than 23 msgpack values"), "{e}");
        // A list header claiming 2^32 - 1 elements in 5 bytes.
        let e = parse_request(&[0x81, 0xa1, b'a', 0xdd, 0xff, 0xff, 0xff, 0xff])
            .unwrap_err()
            .to_string();
        assert!(e.contains("more values than"), "{e}");
        assert!(check_value_count(&req[..req.len() - 3], 1 << 20)
            .unwrap_err()
            .to_string()
            .contains("truncated"));
        // Every prefix is refused or accepted without a panic.
        for n in 0..req.len() {
            let _ = parse_request(&req[..n]);
        }
        assert!(parse_request(&req).is_ok());
    }

    #[test]
    fn bad_arrays_are_named() {
        let e = NdArray::from_value(&nd("<f4", &[3], vec![0; 8]), "point_cloud")
            .unwrap_err()
            .to_string();
        assert!(e.contains("point_cloud") && e.contains("8 bytes"), "{e}");
        let e = NdArray::from_value(&nd("<c8", &[1], vec![0; 8]), "agent_pos")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`agent_pos`") && e.contains("unsupported dtype `<c8`"),
            "{e}"
        );
        let e = NdArray::from_value(&Value::from("x"), "image")
            .unwrap_err()
            .to_string();
        assert!(e.contains("`image`") && e.contains("a string"), "{e}");
        assert!(matches!(
            parse_request(b"\x82\xa1"),
            Err(WireError::NotMsgpack(_))
        ));
        assert!(matches!(
            parse_request(b"\x80\x01"),
            Err(WireError::NotMsgpack(_))
        ));
        assert!(matches!(
            parse_request(&pack(&Value::from(3))),
            Err(WireError::NotAMap)
        ));
    }

    #[test]
    fn encoded_f32_round_trips() {
        let v = f32_array(&[2, 1], &[0.25, -1.0]);
        let back = NdArray::from_value(&v, "a").unwrap();
        assert_eq!(back.shape, vec![2, 1]);
        assert_eq!(back.to_f32("a").unwrap(), vec![0.25, -1.0]);
        // Keys are msgpack bin, as numpy clients require.
        let bytes = pack(&v);
        assert!(bytes.windows(11).any(|w| w == b"__ndarray__"));
        assert_eq!(bytes[1], 0xc4, "first key must be bin8");
    }

    #[test]
    fn request_options_are_read_and_bad_ones_name_their_key() {
        let req = |pairs: Vec<(&str, Value)>| -> Vec<(String, Value)> {
            pairs.into_iter().map(|(k, v)| (k.to_string(), v)).collect()
        };
        assert_eq!(options(&req(vec![])).unwrap(), RequestOptions::default());
        let np_int = Value::Map(vec![
            (
                Value::Binary(b"__npgeneric__".to_vec()),
                Value::Boolean(true),
            ),
            (Value::Binary(b"data".to_vec()), Value::from(7)),
            (Value::Binary(b"dtype".to_vec()), Value::from("<i8")),
        ]);
        let o = options(&req(vec![
            ("num_steps", Value::from(2)),
            ("seed", np_int),
            ("timestamp", Value::F64(12.5)),
        ]))
        .unwrap();
        assert_eq!(
            o,
            RequestOptions {
                num_steps: Some(2),
                seed: Some(7),
                timestamp: Some(12.5),
                full_chunk: false,
            }
        );
        for (key, v, expect) in [
            ("num_steps", Value::from(-1), "negative"),
            ("num_steps", Value::F64(2.5), "expected an integer"),
            ("seed", Value::from("x"), "expected an integer"),
            ("timestamp", Value::F64(f64::NAN), "finite number"),
            ("full_chunk", Value::from(1), "expected a boolean"),
        ] {
            let e = options(&req(vec![(key, v)])).unwrap_err().to_string();
            assert!(e.contains(&format!("`{key}`")) && e.contains(expect), "{e}");
        }
    }
}
