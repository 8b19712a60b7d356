//! Point clouds from a depth camera: a dataset of depth images trains a point-cloud policy,
//! and a request carrying a depth frame is turned into exactly the cloud training saw for the
//! same frame (one implementation, `DepthCamera::cloud`, on both paths); bad depth data and
//! bad cameras are refused with the file, frame or key named.

use burn::tensor::Device;
use maniflow::data::loader::synthetic_buffer;
use maniflow::data::{ArrayF32, ReplayBuffer, TrainingData};
use maniflow::train::TrainState;
use maniflow::weights::HostTensor;
use maniflow::{Config, Observation, Policy};

const W: usize = 20;
const H: usize = 15;

/// `tiny` reading a 20 x 15 depth camera (millimetres, looking down from 1 m, x to the right)
/// as its point cloud, cropped to the box above the table.
fn config(extra: &str) -> Config {
    let tiny = include_str!("../../../configs/tiny.toml")
        .replace("agent_pos_dim = 3\n", "")
        .replace("point_channels = 3\n", "");
    let text = format!(
        "{tiny}\n[features.point_cloud]\nkind = \"point_cloud\"\nshape = [0, 3]\nkey = \"depth\"\n\
         [features.point_cloud.camera]\nwidth = {W}\nheight = {H}\nfx = 18.0\nfy = 18.0\n\
         cx = 9.5\ncy = 7.0\ndepth_unit = \"mm\"\npoints = 64\n\
         extrinsic = [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 1], [0, 0, 0, 1]]\n{extra}\n\
         [features.agent_pos]\nkind = \"low_dim\"\nshape = [3]\nkey = \"state\"\n"
    );
    let text = text.replace(
        "final_norm = \"layernorm\"\n",
        "final_norm = \"layernorm\"\ncrop_min = [-2.0, -2.0, 0.01]\ncrop_max = [2.0, 2.0, 1.0]\n",
    );
    Config::from_toml_str(&text, "depth.toml", &["train.batch_size=4".into()]).unwrap()
}

/// Frame `t`: a table 1000 mm below the camera with a box (600 mm) whose position moves with
/// `t`, and a few pixels without a reading (0).
fn depth_frame(t: usize) -> Vec<f32> {
    let bx = 3 + t % 12;
    (0..H * W)
        .map(|i| {
            let (v, u) = (i / W, i % W);
            if (u + 3 * v + t).is_multiple_of(17) {
                0.0
            } else if (bx..bx + 5).contains(&u) && (4..9).contains(&v) {
                600.0
            } else {
                1000.0 - (u as f32) * 2.0
            }
        })
        .collect()
}

fn buffer(frames: impl Fn(usize) -> Vec<f32>) -> ReplayBuffer {
    let (episodes, len) = (3, 10);
    let t = episodes * len;
    let mut arrays = synthetic_buffer(episodes, len, 8, 2, 3, 0);
    arrays.remove("point_cloud");
    arrays.insert(
        "depth".into(),
        ArrayF32 {
            shape: vec![t, H, W],
            data: (0..t).flat_map(frames).collect(),
            stored_dtype: "uint16".into(),
        },
    );
    ReplayBuffer {
        path: "depth_demos.zarr".into(),
        episode_ends: (1..=episodes).map(|e| e * len).collect(),
        arrays,
        ..Default::default()
    }
}

#[test]
fn a_depth_request_becomes_the_cloud_training_saw() {
    let cfg = config("");
    let data = TrainingData::from_buffer(&buffer(depth_frame), &cfg).unwrap();
    let frames = &data.frames["point_cloud"];
    let k = cfg.encoder.fps_points();
    assert_eq!(frames.frame_len, k * 3);

    // The clouds lie on the box (z = 1 - 0.6 = 0.4 m above the table plane) or the table
    // (z ~ 0); the crop removed nothing above 1 m; normalised values are in [-1, 1].
    assert!(frames
        .data
        .iter()
        .all(|v| (-1.0 - 1e-5..=1.0 + 1e-5).contains(v)));

    // Train two steps, then serve a depth frame: its network input equals training's frame.
    let device = Device::flex();
    let mut state = TrainState::new(&cfg, &device);
    let batch = data.train_batch(0, 0);
    assert_eq!(batch.features["point_cloud"].shape, vec![4, 2, k * 3]);
    for step in 1..=2 {
        let out = state.step(&batch, step, 1e-3);
        assert!(out.losses.iter().all(|(_, v)| v.is_finite()), "{out:?}");
    }
    let policy = Policy::new(cfg.clone(), data.normalizer.clone(), state.ema.clone());
    assert_eq!(
        policy
            .input_feature(policy.features().get("point_cloud").unwrap())
            .shape,
        vec![H, W],
        "requests send the depth image"
    );
    for t in [0usize, 7, 23] {
        let mut two = depth_frame(t);
        two.extend(depth_frame(t));
        let obs = Observation::from_features([
            ("point_cloud", HostTensor::new(vec![1, 2, H, W], two)),
            ("agent_pos", HostTensor::new(vec![1, 2, 3], vec![0.0; 6])),
        ]);
        let inputs = policy.preprocess(&obs, &device).unwrap();
        let got: Vec<f32> = inputs["point_cloud"]
            .clone()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let want = &frames.data[t * k * 3..(t + 1) * k * 3];
        assert_eq!(&got[..k * 3], want, "frame {t}, step 0");
        assert_eq!(&got[k * 3..], want, "frame {t}, step 1");
        let pred = policy.predict(&obs, None, 2, 0, &device).unwrap();
        assert!(pred.action_pred.data.iter().all(|v| v.is_finite()));
    }

    // A request with a cloud instead of a depth image is refused, naming the shape expected.
    let obs = Observation::from_features([
        (
            "point_cloud",
            HostTensor::new(vec![1, 2, 64, 3], vec![0.1; 384]),
        ),
        ("agent_pos", HostTensor::new(vec![1, 2, 3], vec![0.0; 6])),
    ]);
    let e = policy
        .predict(&obs, None, 2, 0, &device)
        .unwrap_err()
        .to_string();
    assert!(e.contains("point_cloud") && e.contains("15, 20"), "{e}");
}

#[test]
fn bad_depth_data_is_refused_with_the_frame_named() {
    let cfg = config("");
    // NaN depth in frame 4.
    let e = TrainingData::from_buffer(
        &buffer(|t| {
            let mut f = depth_frame(t);
            if t == 4 {
                f[30] = f32::NAN;
            }
            f
        }),
        &cfg,
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("depth_demos.zarr") && e.contains("frame 4") && e.contains("row 1, column 10"),
        "{e}"
    );
    // Every point below the crop box: no point left.
    let e = TrainingData::from_buffer(&buffer(|_| vec![1500.0; H * W]), &cfg)
        .unwrap_err()
        .to_string();
    assert!(e.contains("frame 0") && e.contains("crop box"), "{e}");
    // Depth images of another size than the camera's.
    let mut buf = buffer(depth_frame);
    let arr = buf.arrays.get_mut("depth").unwrap();
    arr.shape = vec![arr.shape[0], W, H];
    let e = TrainingData::from_buffer(&buf, &cfg)
        .unwrap_err()
        .to_string();
    assert!(e.contains("depth") && e.contains("[T, 15, 20]"), "{e}");
}

#[test]
fn bad_cameras_are_refused_at_load_with_the_key_named() {
    let load = |text: &str| {
        let tiny = include_str!("../../../configs/tiny.toml")
            .replace("agent_pos_dim = 3\n", "")
            .replace("point_channels = 3\n", "");
        Config::from_toml_str(&format!("{tiny}\n{text}"), "bad.toml", &[])
            .unwrap_err()
            .to_string()
    };
    let cloud = "[features.agent_pos]\nkind = \"low_dim\"\nshape = [3]\n\
                 [features.point_cloud]\nkind = \"point_cloud\"\nshape = [0, 3]\n\
                 [features.point_cloud.camera]\nwidth = 4\nheight = 3\nfy = 2.0\ncx = 1.5\n\
                 cy = 1.0\n";
    let e = load(&format!("{cloud}fx = 0.0\ndepth_unit = \"mm\"\n"));
    assert!(e.contains("features.point_cloud.camera.fx"), "{e}");
    let e = load(&format!("{cloud}fx = -3.0\ndepth_unit = \"mm\"\n"));
    assert!(e.contains("focal length"), "{e}");
    let e = load(&format!("{cloud}fx = 2.0\ndepth_unit = \"cm\"\n"));
    assert!(e.contains("depth_unit") || e.contains("cm"), "{e}");
    let e = load(&format!(
        "{cloud}fx = 2.0\ndepth_unit = \"m\"\nextrinsic = [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n"
    ));
    assert!(e.contains("features.point_cloud.camera.extrinsic"), "{e}");
    let e = load(
        "[features.agent_pos]\nkind = \"low_dim\"\nshape = [3]\n\
         [features.agent_pos.camera]\nwidth = 4\nheight = 3\nfx = 2.0\nfy = 2.0\ncx = 1.5\n\
         cy = 1.0\ndepth_unit = \"m\"\n",
    );
    assert!(e.contains("features.agent_pos.camera"), "{e}");
    // A depth camera gives xyz clouds only.
    let e = load(
        "[features.agent_pos]\nkind = \"low_dim\"\nshape = [3]\n\
         [features.point_cloud]\nkind = \"point_cloud\"\nshape = [0, 6]\n\
         [features.point_cloud.camera]\nwidth = 4\nheight = 3\nfx = 2.0\nfy = 2.0\ncx = 1.5\n\
         cy = 1.0\ndepth_unit = \"m\"\n",
    );
    assert!(e.contains("features.point_cloud.shape"), "{e}");
}
