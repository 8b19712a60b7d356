//! A seeded fuzz run over the sizes an encoder's `config.json` declares (issue 32: a
//! `max_position_embeddings` of 1 panicked in the BERT embedding). Every numeric key of each
//! fixture's config is set, one at a time and in random pairs, to values around what the code
//! assumes (0, 1, 2, the special-token count, just below and above the true size, huge values
//! whose products overflow, negatives and non-integers): loading and encoding must give a value
//! or an error, never a panic, and every embedding that comes out is finite.

use std::path::{Path, PathBuf};

use maniflow_text::TextEncoder;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// SplitMix64: a fixed sequence of pseudo-random numbers.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[(self.next() % items.len() as u64) as usize]
    }
}

/// Values tried for a numeric key whose fixture value is `v`.
fn candidates(v: u64) -> Vec<serde_json::Value> {
    let mut out: Vec<serde_json::Value> = [0, 1, 2, 3, 4, v.saturating_sub(1), v + 1, 2 * v]
        .into_iter()
        .map(serde_json::Value::from)
        .collect();
    out.extend([
        serde_json::Value::from(1u64 << 32),
        serde_json::Value::from(1u64 << 62),
        serde_json::Value::from(u64::MAX),
        serde_json::Value::from(-1),
        serde_json::Value::from(1.5),
        serde_json::Value::from(f64::MAX),
        serde_json::Value::Null,
    ]);
    out
}

/// Loads the encoder in `dir` and encodes a few texts; panics only if the code does.
fn load_and_encode(dir: &Path, case: &str) {
    let outcome = std::panic::catch_unwind(|| {
        let Ok(enc) = TextEncoder::load(dir) else {
            return;
        };
        for text in ["push", "open the drawer and then close it", ""] {
            if let Ok(e) = enc.encode(text) {
                assert!(
                    e.tokens.data.iter().all(|v| v.is_finite()),
                    "{case}: a non-finite embedding of {text:?}"
                );
                assert!(e.ids.len() <= enc.max_tokens(), "{case}: too many tokens");
            }
        }
    });
    assert!(outcome.is_ok(), "{case}: the encoder panicked");
}

#[test]
fn config_sizes_never_panic_the_encoders() {
    let mut rng = Rng(32);
    let tmp = std::env::temp_dir().join(format!("mf-fuzz-text-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    let mut cases = 0;
    for name in ["bert", "t5_relu", "t5_gated"] {
        let src = fixture(name);
        for f in ["model.safetensors", "tokenizer.json"] {
            std::fs::copy(src.join(f), tmp.join(f)).unwrap();
        }
        let config: serde_json::Map<String, serde_json::Value> =
            serde_json::from_str(&std::fs::read_to_string(src.join("config.json")).unwrap())
                .unwrap();
        let numeric: Vec<(String, u64)> = config
            .iter()
            .filter_map(|(k, v)| v.as_u64().map(|n| (k.clone(), n)))
            .collect();
        let mut write = |edits: &[(&str, &serde_json::Value)]| {
            let mut c = config.clone();
            for (k, v) in edits {
                c.insert(k.to_string(), (*v).clone());
            }
            std::fs::write(tmp.join("config.json"), serde_json::to_string(&c).unwrap()).unwrap();
            let case = format!("{name} with {edits:?}");
            load_and_encode(&tmp, &case);
            cases += 1;
        };
        // Each key alone, over all its candidates.
        for (key, v) in &numeric {
            for value in candidates(*v) {
                write(&[(key, &value)]);
            }
        }
        // Random pairs.
        for _ in 0..60 {
            let (k1, v1) = rng.pick(&numeric).clone();
            let (k2, v2) = rng.pick(&numeric).clone();
            let (a, b) = (candidates(v1), candidates(v2));
            let (a, b) = (rng.pick(&a).clone(), rng.pick(&b).clone());
            write(&[(&k1, &a), (&k2, &b)]);
        }
    }
    assert!(cases > 300, "{cases} cases");
    std::fs::remove_dir_all(&tmp).unwrap();
}
