//! One frame of one feature as Rerun shows it, and where actions take the end effector.

use maniflow::weights::HostTensor;
use re_sdk::RecordingStream;

use crate::{RecordError, Result};

/// How an action maps to a place in 3-D, so that a chunk is drawn where it sends the end
/// effector (in the frame of the point clouds).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ActionSpace {
    /// End-effector targets in the table plane, `[x, y]` (the built-in simulator), drawn at
    /// height `z`.
    PlaneTargets {
        /// Height the targets are drawn at.
        z: f32,
    },
    /// End-effector displacements per step, `[dx, dy, dz, ..]` times `scale`, from the position
    /// in the first three entries of `agent_pos` (MetaWorld: `[dx, dy, dz, gripper]`, scale
    /// 1/100).
    Displacements {
        /// Metres per unit of action.
        scale: f32,
    },
    /// Actions without a place in 3-D (joint positions, ...): plotted only.
    Abstract,
}

impl ActionSpace {
    /// The action space of environment `env` (`sim:<task>`, `metaworld:<task>`, or another).
    pub fn for_env(env: &str) -> Self {
        if env.starts_with("sim:") {
            Self::PlaneTargets { z: 0.02 }
        } else if env.starts_with("metaworld:") {
            Self::Displacements { scale: 0.01 }
        } else {
            Self::Abstract
        }
    }

    /// The places `actions` (`[len][action_dim]`, executed one per step from a state whose
    /// `agent_pos` is given) take the end effector to, `[len][3]`; `None` where the space has
    /// no 3-D place or the state does not say where the end effector is.
    pub fn path(&self, actions: &[Vec<f32>], agent_pos: Option<&[f32]>) -> Option<Vec<[f32; 3]>> {
        match *self {
            Self::PlaneTargets { z } => actions
                .iter()
                .map(|a| (a.len() >= 2).then(|| [a[0], a[1], z]))
                .collect(),
            Self::Displacements { scale } => {
                let p = agent_pos.filter(|p| p.len() >= 3)?;
                let mut at = [p[0], p[1], p[2]];
                let mut path = Vec::with_capacity(actions.len());
                for a in actions {
                    if a.len() < 3 {
                        return None;
                    }
                    for i in 0..3 {
                        at[i] += scale * a[i];
                    }
                    path.push(at);
                }
                Some(path)
            }
            Self::Abstract => None,
        }
    }
}

/// How a feature's frames are shown.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum Shown {
    /// `[dim]`: one `Scalars` series per component.
    Vector,
    /// `[points, 3 + ..]`: `Points3D` of the first three channels, coloured by channels 3-5
    /// (0-1 or 0-255) where present.
    Cloud,
    /// `[h, w, 3]` RGB, 0-255.
    Rgb,
}

impl Shown {
    /// How a feature called `name` with frames of `shape` is shown, or why it cannot be.
    pub(crate) fn of(name: &str, shape: &[usize]) -> Result<Self> {
        match shape {
            [] | [_] => Ok(Self::Vector),
            [n, c] if *n > 0 && *c >= 3 => Ok(Self::Cloud),
            [h, w, 3] if *h > 0 && *w > 0 => Ok(Self::Rgb),
            _ => Err(RecordError::Feature {
                name: name.to_string(),
                shape: shape.to_vec(),
                expected: "frames of [dim] (a vector), [points, 3 or more] (a point cloud, xyz \
                           first) or [height, width, 3] (an RGB image)"
                    .into(),
            }),
        }
    }
}

/// Logs `values` (one frame of `shape`) at `path` as `shown` says; errors name `file`.
pub(crate) fn log_frame(
    rec: &RecordingStream,
    file: &std::path::Path,
    path: &str,
    shown: Shown,
    shape: &[usize],
    values: &[f32],
) -> Result<()> {
    let r = match shown {
        Shown::Vector => {
            for (i, v) in values.iter().enumerate() {
                rec.log(
                    format!("{path}/{i}"),
                    &re_sdk_types::archetypes::Scalars::single(*v as f64),
                )
                .map_err(|e| crate::io_err(file, e))?;
            }
            Ok(())
        }
        Shown::Cloud => {
            let c = shape[1];
            let xyz = values.chunks(c).map(|p| [p[0], p[1], p[2]]);
            let mut points = re_sdk_types::archetypes::Points3D::new(xyz).with_radii([0.004]);
            if c >= 6 {
                let scale = if values.chunks(c).any(|p| p[3..6].iter().any(|v| *v > 1.0)) {
                    1.0
                } else {
                    255.0
                };
                let byte = |v: f32| (v * scale).round().clamp(0.0, 255.0) as u8;
                points = points.with_colors(values.chunks(c).map(|p| {
                    re_sdk_types::components::Color::from_rgb(byte(p[3]), byte(p[4]), byte(p[5]))
                }));
            }
            rec.log(path, &points)
        }
        Shown::Rgb => {
            let bytes: Vec<u8> = values
                .iter()
                .map(|v| v.round().clamp(0.0, 255.0) as u8)
                .collect();
            rec.log(
                path,
                &re_sdk_types::archetypes::Image::from_rgb24(
                    bytes,
                    [shape[1] as u32, shape[0] as u32],
                ),
            )
        }
    };
    r.map_err(|e| crate::io_err(file, e))
}

/// Logs one frame of `tensor` at `path` (see [`log_frame`]).
pub(crate) fn log_tensor(
    rec: &RecordingStream,
    file: &std::path::Path,
    path: &str,
    shown: Shown,
    tensor: &HostTensor,
) -> Result<()> {
    log_frame(rec, file, path, shown, &tensor.shape, &tensor.data)
}

/// Logs where `actions` take the end effector as a 3-D path at `path` (nothing where the
/// action space has no place in 3-D).
pub(crate) fn log_path(
    rec: &RecordingStream,
    file: &std::path::Path,
    path: &str,
    space: ActionSpace,
    actions: &[Vec<f32>],
    agent_pos: Option<&[f32]>,
) -> Result<()> {
    let Some(points) = space.path(actions, agent_pos) else {
        return Ok(());
    };
    let r = if points.len() == 1 {
        rec.log(
            path,
            &re_sdk_types::archetypes::Points3D::new(points).with_radii([0.008]),
        )
    } else {
        rec.log(
            path,
            &re_sdk_types::archetypes::LineStrips3D::new([points]).with_radii([0.003]),
        )
    };
    r.map_err(|e| crate::io_err(file, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn displacements_accumulate_from_the_end_effector() {
        let space = ActionSpace::Displacements { scale: 0.01 };
        let path = space
            .path(
                &[vec![1.0, 0.0, -2.0, 0.5], vec![1.0, 3.0, 0.0, 0.5]],
                Some(&[0.1, 0.2, 0.3, 9.0]),
            )
            .unwrap();
        let want = [[0.11, 0.2, 0.28], [0.12, 0.23, 0.28]];
        for (p, w) in path.iter().zip(want) {
            for i in 0..3 {
                assert!((p[i] - w[i]).abs() < 1e-6, "{path:?}");
            }
        }
        // Without the end effector's position there is no path.
        assert_eq!(space.path(&[vec![1.0; 4]], Some(&[0.0, 1.0])), None);
        let plane = ActionSpace::for_env("sim:push");
        assert_eq!(
            plane.path(&[vec![0.3, -0.1]], None),
            Some(vec![[0.3, -0.1, 0.02]])
        );
        assert_eq!(
            ActionSpace::for_env("aloha:insertion").path(&[], None),
            None
        );
    }

    #[test]
    fn features_a_recording_cannot_show_are_named() {
        assert_eq!(Shown::of("agent_pos", &[9]).unwrap(), Shown::Vector);
        assert_eq!(Shown::of("point_cloud", &[512, 6]).unwrap(), Shown::Cloud);
        assert_eq!(Shown::of("img", &[84, 84, 3]).unwrap(), Shown::Rgb);
        let e = Shown::of("voxels", &[4, 4, 4, 2]).unwrap_err().to_string();
        assert!(e.contains("`voxels`") && e.contains("[4, 4, 4, 2]"), "{e}");
    }
}
