//! maniflow's back-projection against the MetaWorld client's own DP3-style cloud: for depth
//! frames rendered by the client (`tests/fixtures/depth_metaworld/`, made by its generator
//! from `maniflow_envs.metaworld_pc`), `DepthCamera::cropped` with the camera table the client
//! writes (`PointCloudCamera.maniflow_camera()`) and the client's crop gives the client's cloud
//! before sampling, point for point.

use std::path::Path;

use maniflow::data::depth_camera::DepthCamera;
use maniflow::data::source::open_dataset;

#[test]
fn back_projection_matches_the_metaworld_clients_cloud() {
    let dir =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/depth_metaworld/frames.zarr");
    let attrs: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(".zattrs")).unwrap()).unwrap();
    let camera: DepthCamera = serde_json::from_value(attrs["depth_camera"].clone()).unwrap();
    camera.check().unwrap();
    let corner = |i: usize| -> [f32; 3] {
        let v: Vec<f32> = attrs["crop"][i]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect();
        [v[0], v[1], v[2]]
    };
    let crop = Some((corner(0), corner(1)));
    let tasks = attrs["tasks"].as_array().unwrap().len();
    let buf = open_dataset(&dir, &["depth", "cloud", "cloud_len"], &[]).unwrap();
    let depth = buf.get("depth").unwrap();
    assert_eq!(depth.shape, vec![tasks, 128, 128]);
    let (clouds, lens) = (buf.get("cloud").unwrap(), buf.get("cloud_len").unwrap());
    for i in 0..tasks {
        let n = lens.frame(i)[0] as usize;
        let theirs = &clouds.frame(i)[..3 * n];
        let ours = camera.cropped(depth.frame(i), None, crop).unwrap();
        let task = &attrs["tasks"][i];
        assert_eq!(ours.len(), theirs.len(), "{task}: points after the crop");
        let worst = ours
            .iter()
            .zip(theirs)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        eprintln!("{task}: {n} points, worst |diff| {worst:.2e} m");
        assert!(worst < 1e-5, "{task}: {worst}");
    }
    // A hand-computed pixel: row 100, column 30 of the first frame.
    let d = depth.frame(0)[100 * 128 + 30] as f64;
    let cam = [
        (30.0 - camera.cx) / camera.fx * d,
        (100.0 - camera.cy) / camera.fy * d,
        d,
    ];
    let m = camera.extrinsic.unwrap();
    let want: Vec<f32> = (0..3)
        .map(|r| (m[r][0] * cam[0] + m[r][1] * cam[1] + m[r][2] * cam[2] + m[r][3]) as f32)
        .collect();
    let all = camera.back_project(depth.frame(0), None).unwrap();
    let zeros_before = depth.frame(0)[..100 * 128 + 30]
        .iter()
        .filter(|v| **v == 0.0)
        .count();
    let j = 100 * 128 + 30 - zeros_before;
    assert_eq!(&all[3 * j..3 * j + 3], &want[..]);
}
