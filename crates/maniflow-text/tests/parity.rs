//! The text encoders against Hugging Face `transformers`: tiny random BERT and T5 encoders (ReLU
//! and gated-GELU feed-forwards) written by `tests/fixtures/make_text_fixtures.py`, with the
//! token ids and last hidden states `transformers` computed for three texts.

use std::path::PathBuf;

use maniflow::weights::read_safetensors;
use maniflow_text::TextEncoder;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn check(name: &str, architecture: &str) {
    let dir = fixture(name);
    let enc = TextEncoder::load(&dir).unwrap();
    assert_eq!(enc.architecture(), architecture);
    assert_eq!(enc.width(), 32);
    let texts: Vec<String> =
        serde_json::from_str(&std::fs::read_to_string(dir.join("texts.json")).unwrap()).unwrap();
    let (expected, _) = read_safetensors(&dir.join("expected.safetensors")).unwrap();
    for (i, text) in texts.iter().enumerate() {
        let e = enc.encode(text).unwrap();
        let ids: Vec<f32> = e.ids.iter().map(|&i| i as f32).collect();
        assert_eq!(
            ids,
            expected[&format!("ids_{i}")].data,
            "{name}: ids of {text:?}"
        );
        let want = &expected[&format!("tokens_{i}")];
        assert_eq!(e.tokens.shape, want.shape, "{name}: {text:?}");
        let diff = e
            .tokens
            .data
            .iter()
            .zip(&want.data)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(diff < 1e-4, "{name}: {text:?} differs by {diff}");
        // The sentence embedding is the mean over tokens.
        let n = want.shape[0];
        for c in 0..32 {
            let mean: f32 = (0..n).map(|r| want.data[r * 32 + c]).sum::<f32>() / n as f32;
            assert!((e.sentence[c] - mean).abs() < 1e-4, "{name}: sentence[{c}]");
        }
        assert!(!e.truncated);
    }
}

#[test]
fn bert_matches_transformers() {
    check("bert", "bert");
}

#[test]
fn t5_with_relu_feed_forward_matches_transformers() {
    check("t5_relu", "t5");
}

#[test]
fn t5_with_gated_gelu_feed_forward_matches_transformers() {
    check("t5_gated", "t5");
}

#[test]
fn missing_files_and_mismatched_weights_are_named() {
    let tmp = std::env::temp_dir().join(format!("mf-text-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).unwrap();
    std::fs::copy(fixture("bert").join("config.json"), tmp.join("config.json")).unwrap();
    let e = TextEncoder::load(&tmp).unwrap_err().to_string();
    assert!(
        e.contains("missing model.safetensors, tokenizer.json (expected"),
        "{e}"
    );
    // BERT's config with T5's weights: the first missing tensor is named with its shape.
    std::fs::copy(
        fixture("t5_relu").join("model.safetensors"),
        tmp.join("model.safetensors"),
    )
    .unwrap();
    std::fs::copy(
        fixture("bert").join("tokenizer.json"),
        tmp.join("tokenizer.json"),
    )
    .unwrap();
    let e = TextEncoder::load(&tmp).unwrap_err().to_string();
    assert!(
        e.contains("embeddings.word_embeddings.weight") && e.contains("model.safetensors"),
        "{e}"
    );
    // Config values the encoder cannot use name the file and the key.
    for f in ["model.safetensors", "tokenizer.json"] {
        std::fs::copy(fixture("t5_relu").join(f), tmp.join(f)).unwrap();
    }
    let t5 = std::fs::read_to_string(fixture("t5_relu").join("config.json")).unwrap();
    for (from, to, key) in [
        (
            r#""relative_attention_num_buckets": 8"#,
            r#""relative_attention_num_buckets": 2"#,
            "relative_attention_num_buckets",
        ),
        (r#""d_model": 32"#, r#""d_model": 0"#, "d_model"),
        (
            r#""feed_forward_proj": "relu""#,
            r#""feed_forward_proj": "swish""#,
            "feed_forward_proj",
        ),
    ] {
        assert!(t5.contains(from), "{from}");
        std::fs::write(tmp.join("config.json"), t5.replace(from, to)).unwrap();
        let e = TextEncoder::load(&tmp).unwrap_err().to_string();
        assert!(e.contains(key) && e.contains("config.json"), "{e}");
    }
    // An unknown architecture names the key.
    std::fs::write(tmp.join("config.json"), r#"{"model_type": "gpt2"}"#).unwrap();
    let e = TextEncoder::load(&tmp).unwrap_err().to_string();
    assert!(e.contains("model_type") && e.contains("gpt2"), "{e}");
    std::fs::remove_dir_all(&tmp).unwrap();
}

#[test]
fn long_texts_are_cut_to_the_encoder_limit_and_flagged() {
    let enc = TextEncoder::load(&fixture("bert")).unwrap();
    assert_eq!(enc.max_tokens(), 64);
    let long = "push the block ".repeat(40);
    let e = enc.encode(&long).unwrap();
    assert!(e.truncated);
    assert_eq!(e.ids.len(), 64);
    // The special tokens stay: [CLS] first, [SEP] last.
    assert_eq!((e.ids[0], e.ids[63]), (2, 3));
}
