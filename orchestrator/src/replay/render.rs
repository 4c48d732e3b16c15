//! `orchestrator render`: a policy's deterministic episodes as a video, drawn headless by MuJoCo's
//! own renderer (mujoco-rs, EGL on Mesa's software rasterizer: no display, no GPU) with the task's
//! Gymnasium camera, at the task's frame rate, to MP4 (ffmpeg) or an animated GIF.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};

use actor::task::Env;
use anyhow::{Context, bail};
use mujoco_rs::renderer::MjRenderer;
use serde_json::json;

use crate::replay::eval::PolicyRunner;

/// The Debian packages rendering needs, as scripts/setup.sh installs them.
const SYSTEM_PACKAGES: &str = include_str!("../../../scripts/render-packages.txt");

/// What to run when rendering's system packages are missing.
fn install_hint() -> String {
    format!(
        "apt-get install -y {} (as root; scripts/setup.sh does this as root)",
        SYSTEM_PACKAGES.trim()
    )
}

/// Rendering's system libraries are here: EGL can be loaded, and ffmpeg runs when `mp4`. Checked
/// before a run with `--video-every` starts, so it fails at once with the command that fixes it.
pub fn check_system(mp4: bool) -> anyhow::Result<()> {
    // SAFETY: dlopen of a system library by name, closed again; no symbol is used.
    let egl = unsafe { libc::dlopen(c"libEGL.so.1".as_ptr(), libc::RTLD_LAZY | libc::RTLD_LOCAL) };
    if egl.is_null() {
        bail!(
            "rendering needs EGL (libEGL.so.1 is not installed): {}",
            install_hint()
        );
    }
    // SAFETY: the handle dlopen returned above.
    unsafe { libc::dlclose(egl) };
    let ffmpeg = Command::new("ffmpeg")
        .arg("-version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status();
    if mp4 && !ffmpeg.is_ok_and(|s| s.success()) {
        bail!(
            "an MP4 needs ffmpeg, which does not run here: {}",
            install_hint()
        );
    }
    Ok(())
}

#[derive(Debug, Clone, clap::Args)]
pub struct RenderArgs {
    #[command(flatten)]
    pub source: super::source::PolicySource,
    /// Episodes to record, one after the other.
    #[arg(long, default_value_t = 1)]
    pub episodes: usize,
    #[command(flatten)]
    pub seed: crate::args::EpisodeSeed,
    /// End each episode after at most N steps [default: the run's or the task's time limit].
    #[arg(long, value_name = "N")]
    pub max_episode_len: Option<usize>,
    /// The video: `.mp4` (H.264 through ffmpeg) or `.gif` (at most 50 frames/s, so faster tasks
    /// keep every k-th frame).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Frame width in pixels (Gymnasium's 480; at most the model's offscreen width, 640).
    #[arg(long, default_value_t = 480)]
    pub width: u32,
    /// Frame height in pixels (Gymnasium's 480; at most the model's offscreen height, 480).
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    #[command(flatten)]
    pub assets: actor::cli::Assets,
}

/// What a render wrote.
#[derive(Debug, Clone, serde::Serialize)]
pub struct RenderResult {
    pub task: String,
    pub out: PathBuf,
    pub episodes: usize,
    pub returns: Vec<f64>,
    pub lengths: Vec<usize>,
    /// Frames of the episodes: one after each reset and one after each step.
    pub frames_rendered: usize,
    /// Frames in the file (a GIF of a task faster than 50 frames/s keeps every k-th).
    pub frames_written: usize,
    pub width: u32,
    pub height: u32,
    /// The task's frame rate, round(1 / dt), as Gymnasium's render_fps.
    pub fps: u32,
}

/// The video container, from the file name.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Format {
    Mp4,
    Gif,
}

impl Format {
    pub fn of(path: &Path) -> anyhow::Result<Format> {
        match path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase)
        {
            Some(e) if e == "mp4" => Ok(Format::Mp4),
            Some(e) if e == "gif" => Ok(Format::Gif),
            _ => bail!(
                "--out {}: the video's name must end in .mp4 or .gif",
                path.display()
            ),
        }
    }
}

/// The arguments' own errors (a usage error), before anything is loaded.
pub fn check(args: &RenderArgs) -> anyhow::Result<Format> {
    if args.episodes == 0 {
        bail!("--episodes must be ≥ 1");
    }
    let format = Format::of(&args.out)?;
    if args.width == 0 || args.height == 0 {
        bail!("--width and --height must be ≥ 1");
    }
    if format == Format::Mp4 && (args.width % 2 == 1 || args.height % 2 == 1) {
        bail!("an MP4 (H.264, yuv420p) needs an even --width and --height");
    }
    Ok(format)
}

/// The policy and its environment: every error here is the input's (a usage error).
pub fn prepare(args: &RenderArgs) -> anyhow::Result<(PolicyRunner, Format)> {
    let format = check(args)?;
    check_system(format == Format::Mp4)?;
    let mut runner = PolicyRunner::load(
        &args.source,
        None,
        args.seed.seed,
        false,
        args.assets.dir.as_deref(),
        args.max_episode_len,
    )?;
    let global = &runner.driver.env.mujoco().model().vis().global;
    let (max_w, max_h) = (global.offwidth as u32, global.offheight as u32);
    if args.width > max_w || args.height > max_h {
        bail!(
            "{}×{} is larger than the model's offscreen buffer ({max_w}×{max_h}); pass a \
             smaller --width/--height",
            args.width,
            args.height
        );
    }
    Ok((runner, format))
}

/// Renders the episodes into `args.out` with a [`prepare`]d policy.
pub fn run(
    args: &RenderArgs,
    (mut runner, format): (PolicyRunner, Format),
) -> anyhow::Result<RenderResult> {
    let spec = runner.env().spec();
    let fps = (1.0 / runner.env().dt()).round().max(1.0) as u32;
    let mut renderer: Option<MjRenderer> = None;
    let mut sink = VideoSink::create(&args.out, format, args.width, args.height, fps)?;
    let (mut returns, mut lengths, mut frames) = (Vec::new(), Vec::new(), 0usize);
    for _ in 0..args.episodes {
        let (ret, len) = runner.episode(|env| {
            // Gymnasium frames its camera on the first frame's geoms, after the first reset.
            if renderer.is_none() {
                renderer = Some(new_renderer(env, args.width, args.height)?);
            }
            frames += 1;
            if !sink.wants_next() {
                return sink.skip();
            }
            let r = renderer.as_mut().expect("just built");
            let rgb = actor::task::render::frame(r, env).map_err(anyhow::Error::msg)?;
            sink.push(rgb)
        })?;
        returns.push(ret);
        lengths.push(len);
    }
    let frames_written = sink.finish()?;
    Ok(RenderResult {
        task: spec.gym_id(),
        out: args.out.clone(),
        episodes: args.episodes,
        returns,
        lengths,
        frames_rendered: frames,
        frames_written,
        width: args.width,
        height: args.height,
        fps,
    })
}

/// [`actor::task::render::renderer`], its error saying what to install.
fn new_renderer(env: &mut Env, width: u32, height: u32) -> anyhow::Result<MjRenderer> {
    actor::task::render::renderer(env, width, height)
        .map_err(|e| anyhow::anyhow!("{e}: {}", install_hint()))
}

/// Frames into a video file, written under a temporary name and renamed when complete, so a
/// failed render leaves no partial video.
struct VideoSink {
    kind: Kind,
    partial: PartialFile,
    out: PathBuf,
}

enum Kind {
    Mp4 {
        child: Child,
        stdin: ChildStdin,
        frames: usize,
    },
    Gif {
        encoder: gif::Encoder<std::io::BufWriter<std::fs::File>>,
        width: u16,
        height: u16,
        every: usize,
        delay_cs: u16,
        seen: usize,
        written: usize,
    },
}

/// Removes the file when dropped, unless it was kept.
struct PartialFile(Option<PathBuf>);

impl PartialFile {
    fn keep_as(mut self, out: &Path) -> anyhow::Result<()> {
        let tmp = self.0.take().expect("a partial file");
        std::fs::rename(&tmp, out)
            .with_context(|| format!("moving {} to {}", tmp.display(), out.display()))
    }
}

impl Drop for PartialFile {
    fn drop(&mut self) {
        if let Some(path) = self.0.take() {
            let _ = std::fs::remove_file(path);
        }
    }
}

/// The GIF frame step and delay for a frame rate: GIF delays are whole hundredths of a second
/// and players slow anything under 2, so keep every k-th frame with the delay nearest k/fps.
pub fn gif_timing(fps: u32) -> (usize, u16) {
    let exact = |k: u32| 100.0 * k as f64 / fps as f64;
    let error = |k: u32| (exact(k).round() - exact(k)).abs() / exact(k);
    let k = (1..=10)
        .filter(|&k| exact(k) >= 1.5)
        .find(|&k| error(k) < 0.01)
        .unwrap_or_else(|| (1..=10).find(|&k| exact(k) >= 1.5).unwrap_or(10));
    (k as usize, exact(k).round().max(2.0) as u16)
}

impl VideoSink {
    fn create(
        out: &Path,
        format: Format,
        width: u32,
        height: u32,
        fps: u32,
    ) -> anyhow::Result<VideoSink> {
        let name = out.file_name().context("--out names no file")?;
        // ffmpeg picks the container from the name, so the temporary one keeps the extension.
        let tmp = out.with_file_name(format!(".partial-{}", name.to_string_lossy()));
        let partial = PartialFile(Some(tmp.clone()));
        let kind = match format {
            Format::Mp4 => {
                let mut child = Command::new("ffmpeg")
                    .args(["-hide_banner", "-loglevel", "error", "-y", "-f", "rawvideo"])
                    .args(["-pix_fmt", "rgb24", "-s", &format!("{width}x{height}")])
                    .args(["-framerate", &fps.to_string(), "-i", "-"])
                    .args(["-c:v", "libx264", "-pix_fmt", "yuv420p", "-crf", "20"])
                    .args(["-movflags", "+faststart"])
                    .arg(&tmp)
                    .stdin(Stdio::piped())
                    .stdout(Stdio::null())
                    .stderr(Stdio::piped())
                    .spawn()
                    .map_err(|e| {
                        anyhow::anyhow!(
                            "cannot run ffmpeg ({e}); write a .gif, or {}",
                            install_hint()
                        )
                    })?;
                let stdin = child.stdin.take().context("ffmpeg's input")?;
                Kind::Mp4 {
                    child,
                    stdin,
                    frames: 0,
                }
            }
            Format::Gif => {
                let (w, h) = (
                    u16::try_from(width).context("a GIF is at most 65535 pixels wide")?,
                    u16::try_from(height).context("a GIF is at most 65535 pixels high")?,
                );
                let file = std::fs::File::create(&tmp)
                    .with_context(|| format!("creating {}", tmp.display()))?;
                let mut encoder = gif::Encoder::new(std::io::BufWriter::new(file), w, h, &[])
                    .context("starting the GIF")?;
                encoder
                    .set_repeat(gif::Repeat::Infinite)
                    .context("writing the GIF")?;
                let (every, delay_cs) = gif_timing(fps);
                Kind::Gif {
                    encoder,
                    width: w,
                    height: h,
                    every,
                    delay_cs,
                    seen: 0,
                    written: 0,
                }
            }
        };
        Ok(VideoSink {
            kind,
            partial,
            out: out.to_path_buf(),
        })
    }

    /// Whether the next frame goes into the file (a GIF keeps every k-th): only those are drawn.
    fn wants_next(&self) -> bool {
        match &self.kind {
            Kind::Mp4 { .. } => true,
            Kind::Gif { every, seen, .. } => *seen % *every == 0,
        }
    }

    /// The next frame is left out (see [`VideoSink::wants_next`]).
    fn skip(&mut self) -> anyhow::Result<()> {
        if let Kind::Gif { seen, .. } = &mut self.kind {
            *seen += 1;
        }
        Ok(())
    }

    fn push(&mut self, rgb: &[u8]) -> anyhow::Result<()> {
        match &mut self.kind {
            Kind::Mp4 { stdin, frames, .. } => {
                stdin
                    .write_all(rgb)
                    .context("ffmpeg stopped taking frames")?;
                *frames += 1;
            }
            Kind::Gif {
                encoder,
                width,
                height,
                every,
                delay_cs,
                seen,
                written,
            } => {
                if *seen % *every == 0 {
                    let mut frame = gif::Frame::from_rgb_speed(*width, *height, rgb, 10);
                    frame.delay = *delay_cs;
                    encoder.write_frame(&frame).context("writing a GIF frame")?;
                    *written += 1;
                }
                *seen += 1;
            }
        }
        Ok(())
    }

    /// Completes the file and moves it to its name; returns the frames written.
    fn finish(self) -> anyhow::Result<usize> {
        let written = match self.kind {
            Kind::Mp4 {
                child,
                stdin,
                frames,
            } => {
                drop(stdin);
                let output = child.wait_with_output().context("waiting for ffmpeg")?;
                if !output.status.success() {
                    bail!(
                        "ffmpeg failed ({}): {}",
                        output.status,
                        String::from_utf8_lossy(&output.stderr).trim()
                    );
                }
                frames
            }
            Kind::Gif {
                encoder, written, ..
            } => {
                let mut file = encoder.into_inner().context("finishing the GIF")?;
                file.flush().context("writing the GIF")?;
                written
            }
        };
        self.partial.keep_as(&self.out)?;
        Ok(written)
    }
}

/// Prints a human line, then the JSON line.
pub fn print(r: &RenderResult) {
    let line = format!(
        "{}: {} episode(s), return {}, {} frames at {} frames/s ({}×{}) -> {}",
        r.task,
        r.episodes,
        r.returns
            .iter()
            .map(|x| format!("{x:.1}"))
            .collect::<Vec<_>>()
            .join(", "),
        r.frames_written,
        r.fps,
        r.width,
        r.height,
        r.out.display()
    );
    stdio::print_stdout(&format!("{line}\n{}\n", json!(r)));
}

#[cfg(test)]
mod tests {
    use super::gif_timing;

    #[test]
    fn gif_timing_keeps_the_tasks_speed() {
        // (fps, every k-th frame, delay in 1/100 s): Hopper 125, Humanoid 67, HalfCheetah 20.
        assert_eq!(gif_timing(125), (5, 4));
        assert_eq!(gif_timing(20), (1, 5));
        assert_eq!(gif_timing(50), (1, 2));
        let (k, delay) = gif_timing(67);
        let played = k as f64 / (delay as f64 / 100.0);
        assert!((played - 67.0).abs() / 67.0 < 0.02, "{k} {delay}");
    }
}
