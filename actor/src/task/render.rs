//! MuJoCo's offscreen renderer with a task's Gymnasium camera, for `orchestrator render` and the
//! Python package's `render()`: EGL (Mesa's software rasterizer will do), loaded at run time.

use mujoco_rs::prelude::*;
pub use mujoco_rs::renderer::MjRenderer;

use super::Env;

/// An offscreen renderer of `env` with the task's Gymnasium camera: a free camera looking at the
/// median of the geoms from `stat.extent` away, then the task's `default_camera_config`. Where
/// that names a body to track, ours follows it (MuJoCo's free camera would ignore trackbodyid); a
/// task that runs (a forward reward) but names none (HalfCheetah, Swimmer, Ant) follows its root
/// body, so the runner stays in the frame. Build it after the first reset: Gymnasium frames its
/// camera on the first frame's geoms. The error is MuJoCo's, for the caller to say what to install.
pub fn renderer(env: &mut Env, width: u32, height: u32) -> Result<MjRenderer, String> {
    let camera = env.camera();
    let data = env.mujoco();
    let model = data.model();
    let mut cam = MjvCamera::default();
    let geoms = data.geom_xpos();
    for axis in 0..3 {
        let mut column: Vec<f64> = geoms.iter().map(|p| p[axis]).collect();
        cam.lookat[axis] = median(&mut column);
    }
    cam.distance = model.stat().extent;
    if let Some(lookat) = camera.lookat {
        cam.lookat = lookat;
    }
    if let Some(d) = camera.distance {
        cam.distance = d;
    }
    if let Some(e) = camera.elevation {
        cam.elevation = e;
    }
    if let Some(a) = camera.azimuth {
        cam.azimuth = a;
    }
    if let Some(body) = camera.track_body {
        cam.type_ = MjtCamera::mjCAMERA_TRACKING as i32;
        cam.trackbodyid = body as i32;
    }
    MjRenderer::builder()
        .width(width)
        .height(height)
        .rgb(true)
        .depth(false)
        .camera(cam)
        .build(model)
        .map_err(|e| format!("could not create an offscreen OpenGL context through EGL ({e:?})"))
}

/// One frame of `env`'s current state: RGB bytes, `height` rows of `width` pixels, top row first.
pub fn frame<'r>(renderer: &'r mut MjRenderer, env: &mut Env) -> Result<&'r [u8], String> {
    renderer
        .sync_data(env.mujoco())
        .map_err(|e| format!("updating the scene: {e:?}"))?;
    renderer
        .render()
        .map_err(|e| format!("rendering a frame: {e:?}"))?;
    renderer
        .rgb_flat()
        .ok_or_else(|| "the renderer drew no RGB image".to_string())
}

/// numpy's median: the middle value, or the mean of the two middle values.
fn median(values: &mut [f64]) -> f64 {
    values.sort_by(f64::total_cmp);
    let n = values.len();
    match n {
        0 => 0.0,
        _ if n % 2 == 1 => values[n / 2],
        _ => (values[n / 2 - 1] + values[n / 2]) / 2.0,
    }
}
