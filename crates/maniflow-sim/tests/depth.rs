//! The simulator's depth images: back-projected with the sim's own `DepthCamera` they give the
//! points of its ray-cast cloud, and the `sim_depth` preset carries that camera.

use maniflow_sim::{depth_camera, make_env, DepthView, ObsOptions, DEPTH, TASKS};

/// Rays of the 72 x 72 camera: a cloud of this many points holds every cropped hit, in ray
/// order, before farthest-point sampling repeats them.
const ALL: usize = 72 * 72;

#[test]
fn back_projected_depth_is_the_sims_cloud() {
    let crop = ([-0.45, -0.45, 0.008], [0.45, 0.45, 0.3]);
    for (name, _) in TASKS {
        let mut env = make_env(
            name,
            ObsOptions {
                n_points: ALL,
                depth: DepthView::Beside,
                ..ObsOptions::default()
            },
        )
        .unwrap();
        let obs = env.reset(5);
        let cloud = obs.get("point_cloud").unwrap();
        let depth = obs.get(DEPTH).unwrap();
        assert_eq!(depth.shape, vec![72, 72]);
        let ours = depth_camera(ALL)
            .cropped(&depth.data, None, Some(crop))
            .unwrap();
        let n = ours.len() / 3;
        assert!(n > 20, "{name}: {n} points above the table");
        let worst = ours
            .iter()
            .zip(&cloud.data[..3 * n])
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "{name}: back-projection differs by {worst} m");
        // Past the cropped points the sim's cloud starts over (FPS cycles through them).
        assert_eq!(&cloud.data[3 * n..3 * n + 3], &cloud.data[..3]);
    }
}

#[test]
fn as_cloud_sends_the_depth_image_as_the_point_cloud_feature() {
    let mut env = make_env(
        "push",
        ObsOptions {
            depth: DepthView::AsCloud,
            ..ObsOptions::default()
        },
    )
    .unwrap();
    let obs = env.reset(1);
    let pc = obs.get("point_cloud").unwrap();
    assert_eq!(pc.shape, vec![72, 72]);
    assert!(pc.data.iter().all(|d| d.is_finite() && *d >= 0.0));
    assert!(pc.data.iter().any(|d| *d > 0.5), "the table is ~0.9 m away");
    let spec = env.spec();
    assert_eq!(spec.feature("point_cloud").unwrap().shape, vec![72, 72]);
}

#[test]
fn the_sim_depth_preset_carries_the_sims_camera() {
    let cfg = maniflow::Config::load("sim_depth", &[]).unwrap();
    let cam = cfg.features["point_cloud"].camera.clone().unwrap();
    let sim = depth_camera(256);
    assert_eq!(
        (cam.width, cam.height, cam.depth_unit),
        (sim.width, sim.height, sim.depth_unit)
    );
    assert_eq!(cam.points, sim.points);
    for (a, b) in [cam.fx, cam.fy, cam.cx, cam.cy]
        .iter()
        .zip([sim.fx, sim.fy, sim.cx, sim.cy])
    {
        assert!((a - b).abs() < 1e-9, "intrinsics {a} vs {b}");
    }
    let (a, b) = (cam.extrinsic.unwrap(), sim.extrinsic.unwrap());
    for (x, y) in a.iter().flatten().zip(b.iter().flatten()) {
        assert!((x - y).abs() < 1e-7, "extrinsic {a:?} vs {b:?}");
    }
    assert_eq!(
        cfg.encoder.crop_min.zip(cfg.encoder.crop_max),
        Some(([-0.45, -0.45, 0.008], [0.45, 0.45, 0.3])),
        "the sim camera's crop box"
    );
}
