//! Reading a replay buffer written by Python zarr 2.18 in the DP3 layout
//! (`tests/fixtures/zarr/tiny_dp3.zarr`, made by `make_zarr_fixture.py`): Blosc zstd, chunks of
//! 100 frames with a partial last chunk, int64 `meta/episode_ends`.

use std::path::Path;

use maniflow::data::replay_buffer::ReplayBuffer;
use maniflow::data::sampler::SequenceSampler;

#[test]
fn python_written_dp3_buffer_reads_exactly() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/zarr/tiny_dp3.zarr");
    let buf = ReplayBuffer::open(&path, &[]).unwrap();
    assert_eq!(buf.episode_ends, vec![30, 75, 225]);
    let keys: Vec<&str> = buf.arrays.keys().map(|k| k.as_str()).collect();
    assert_eq!(keys, vec!["action", "point_cloud", "state"]);
    let action = buf.get("action").unwrap();
    let state = buf.get("state").unwrap();
    let pc = buf.get("point_cloud").unwrap();
    assert_eq!(action.shape, vec![225, 4]);
    assert_eq!(state.shape, vec![225, 9]);
    assert_eq!(pc.shape, vec![225, 16, 3]);
    assert_eq!(action.stored_dtype, "float32");
    // The values follow the generator's formulas in every chunk, including the partial last one.
    for t in [0usize, 29, 30, 99, 100, 150, 224] {
        for c in 0..4 {
            let want = (t as f64 + 0.1 * c as f64) as f32;
            assert_eq!(action.frame(t)[c], want, "action[{t}, {c}]");
        }
        for c in 0..9 {
            assert_eq!(
                state.frame(t)[c],
                (-(t as f64) + 0.01 * c as f64) as f32,
                "state[{t}, {c}]"
            );
        }
        for p in [0usize, 7, 15] {
            for c in 0..3 {
                let want = (0.001 * t as f64 + p as f64 + 10.0 * c as f64) as f32;
                assert_eq!(pc.frame(t)[p * 3 + c], want, "point_cloud[{t}, {p}, {c}]");
            }
        }
    }
    // Per-channel min/max as `data inspect` reports them.
    let mm = action.channel_min_max();
    assert_eq!(mm[0], (0.0, 224.0));
    // Windows never cross episode boundaries.
    let s = SequenceSampler::new(&buf.episode_ends, &[0, 1, 2], 4, 1, 2);
    assert_eq!(
        s.len(),
        (30 - 4 + 3 + 1) + (45 - 4 + 3 + 1) + (150 - 4 + 3 + 1)
    );
}
