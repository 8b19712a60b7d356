//! Encoder folders whose config or weights the code cannot use: each is refused with an error
//! naming the file and the key or tensor, never a panic or a silent NaN embedding.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use maniflow::weights::{read_safetensors, to_safetensors_bytes, HostTensor};
use maniflow_text::TextEncoder;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// A copy of the BERT fixture in a fresh folder, with `config.json`'s text and the weights
/// edited by the callers.
fn bert_copy(
    tag: &str,
    edit_config: impl Fn(&str) -> String,
    edit_weights: impl Fn(&mut BTreeMap<String, HostTensor>),
) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("mf-bad-text-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let src = fixture("bert");
    let config = std::fs::read_to_string(src.join("config.json")).unwrap();
    std::fs::write(dir.join("config.json"), edit_config(&config)).unwrap();
    std::fs::copy(src.join("tokenizer.json"), dir.join("tokenizer.json")).unwrap();
    let (mut tensors, _) = read_safetensors(&src.join("model.safetensors")).unwrap();
    edit_weights(&mut tensors);
    std::fs::write(
        dir.join("model.safetensors"),
        to_safetensors_bytes(&tensors, None),
    )
    .unwrap();
    dir
}

/// Keeps the first `rows` rows of the position table.
fn positions(rows: usize) -> impl Fn(&mut BTreeMap<String, HostTensor>) {
    move |t| {
        let name = "embeddings.position_embeddings.weight";
        let p = t.get_mut(name).expect(name);
        let width = p.shape[1];
        p.data.truncate(rows * width);
        p.shape = vec![rows, width];
    }
}

fn max_positions(n: usize) -> impl Fn(&str) -> String {
    move |c| {
        let from = r#""max_position_embeddings": 64"#;
        assert!(c.contains(from));
        c.replace(from, &format!(r#""max_position_embeddings": {n}"#))
    }
}

fn cleanup(dir: &Path) {
    std::fs::remove_dir_all(dir).unwrap();
}

#[test]
fn a_position_table_too_short_for_the_special_tokens_is_refused_naming_the_key() {
    // BERT wraps every text in [CLS] .. [SEP]: one or two positions leave no room for the text
    // (this panicked with an index out of bounds in the embedding).
    for n in [1, 2] {
        let dir = bert_copy(&format!("pos{n}"), max_positions(n), positions(n));
        let e = TextEncoder::load(&dir).unwrap_err().to_string();
        assert!(
            e.contains("config.json")
                && e.contains("`max_position_embeddings` is")
                && e.contains("at least 3"),
            "{e}"
        );
        cleanup(&dir);
    }
    // Three positions: one token of text between the special tokens.
    let dir = bert_copy("pos3", max_positions(3), positions(3));
    let enc = TextEncoder::load(&dir).unwrap();
    assert_eq!(enc.max_tokens(), 3);
    let e = enc.encode("push the block to the goal").unwrap();
    assert_eq!(e.ids.len(), 3);
    assert!(e.truncated);
    assert_eq!((e.ids[0], e.ids[2]), (2, 3), "[CLS] and [SEP] stay");
    assert!(e.tokens.data.iter().all(|v| v.is_finite()));
    cleanup(&dir);
}

#[test]
fn non_finite_weights_are_refused_naming_the_file_and_tensor() {
    for (tag, value) in [("nan", f32::NAN), ("inf", f32::INFINITY)] {
        let dir = bert_copy(tag, str::to_string, |t| {
            t.get_mut("encoder.layer.1.output.dense.weight")
                .unwrap()
                .data[5] = value;
        });
        let e = TextEncoder::load(&dir).unwrap_err().to_string();
        assert!(
            e.contains("model.safetensors")
                && e.contains("encoder.layer.1.output.dense.weight")
                && e.contains("non-finite"),
            "{e}"
        );
        cleanup(&dir);
    }
}

#[test]
fn finite_weights_that_overflow_give_an_error_not_a_nan_embedding() {
    let dir = bert_copy("overflow", str::to_string, |t| {
        for name in [
            "embeddings.word_embeddings.weight",
            "embeddings.position_embeddings.weight",
        ] {
            t.get_mut(name).unwrap().data.fill(3e38);
        }
    });
    let enc = TextEncoder::load(&dir).unwrap();
    let e = enc.encode("open the drawer").unwrap_err().to_string();
    assert!(
        e.contains("model.safetensors") && e.contains("not finite"),
        "{e}"
    );
    cleanup(&dir);
}

#[test]
fn a_non_finite_layer_norm_epsilon_is_refused() {
    let dir = bert_copy(
        "eps",
        |c| c.replace(r#""layer_norm_eps": 1e-12"#, r#""layer_norm_eps": -1.0"#),
        |_| {},
    );
    let e = TextEncoder::load(&dir).unwrap_err().to_string();
    assert!(
        e.contains("layer_norm_eps") && e.contains("config.json"),
        "{e}"
    );
    cleanup(&dir);
}

/// Issue 32: a `tokenizer.json` that is a link to `/dev/zero` was reported as missing (and read
/// without bound by the tokenizer library). It is named for what it is, and read with a bound.
#[cfg(unix)]
#[test]
fn a_tokenizer_that_is_a_device_is_named_not_called_missing() {
    let dir = bert_copy("devzero", str::to_string, |_| {});
    std::fs::remove_file(dir.join("tokenizer.json")).unwrap();
    std::os::unix::fs::symlink("/dev/zero", dir.join("tokenizer.json")).unwrap();
    let e = TextEncoder::load(&dir).unwrap_err().to_string();
    assert!(
        e.contains("tokenizer.json") && e.contains("not a regular file") && !e.contains("missing"),
        "{e}"
    );
    cleanup(&dir);
}
