//! `orchestrator render`: a short render of a real (briefly trained) policy has the expected frame
//! count and size, its frames are not blank, consecutive frames differ, and the file decodes (the
//! GIF with the gif crate, the MP4 with ffprobe/ffmpeg).

use std::path::Path;
use std::process::{Command, Output};

use integration_tests::{TempDir, bin, rendering_missing};

fn orchestrator(args: &[&str]) -> Output {
    Command::new(bin("orchestrator"))
        .args(args)
        .output()
        .expect("run orchestrator")
}

fn last_json(out: &Output) -> serde_json::Value {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout.clone()).expect("utf8");
    serde_json::from_str(text.lines().last().expect("a line")).expect("JSON")
}

/// A 2048-step InvertedPendulum run: a real model file, made in a second.
fn trained_run(tmp: &TempDir) -> String {
    let run = tmp.path().join("run");
    let run_s = run.to_str().expect("utf8").to_string();
    let out = orchestrator(&[
        "up",
        "--serial",
        "--task",
        "InvertedPendulum",
        "--total-steps",
        "2048",
        "--run-dir",
        &run_s,
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    run_s
}

/// A [`trained_run`] in a new temp dir, or None (the test skipped) where rendering's packages
/// are missing outside CI.
fn trained_run_if_rendering(test: &str, tag: &str) -> Option<(TempDir, String)> {
    if rendering_missing(test) {
        return None;
    }
    let tmp = TempDir::new(tag);
    let run = trained_run(&tmp);
    Some((tmp, run))
}

/// Frames a render of 2 episodes must have: one after each reset and after each step, with the
/// episode lengths that `eval` (a separate command) measures on the same seed.
fn expected_frames(run: &str) -> usize {
    let eval = last_json(&orchestrator(&[
        "eval",
        "--run",
        run,
        "--episodes",
        "2",
        "--seed",
        "7",
    ]));
    let mean = eval["length_mean"].as_f64().expect("length_mean");
    (2.0 * mean).round() as usize + 2
}

/// Each frame is not one flat colour, and differs from the one before.
fn check_frames(frames: &[Vec<u8>], what: &str) {
    for (i, f) in frames.iter().enumerate() {
        assert!(
            f.chunks(3).any(|p| p != &f[..3]),
            "{what}: frame {i} is blank"
        );
    }
    for (i, pair) in frames.windows(2).enumerate() {
        assert_ne!(
            pair[0],
            pair[1],
            "{what}: frames {i} and {} are equal",
            i + 1
        );
    }
}

fn render(run: &str, out: &Path) -> serde_json::Value {
    last_json(&orchestrator(&[
        "render",
        "--run",
        run,
        "--episodes",
        "2",
        "--seed",
        "7",
        "--width",
        "160",
        "--height",
        "120",
        "--out",
        out.to_str().expect("utf8"),
    ]))
}

#[test]
fn a_gif_render_has_every_frame_and_decodes() {
    let Some((tmp, run)) =
        trained_run_if_rendering("a_gif_render_has_every_frame_and_decodes", "render-gif")
    else {
        return;
    };
    let want = expected_frames(&run);
    let gif_path = tmp.path().join("episodes.gif");
    let report = render(&run, &gif_path);
    // InvertedPendulum runs at 25 frames/s, under GIF's 50: every frame is kept, 4 cs apart.
    assert_eq!(report["fps"], 25);
    assert_eq!(report["frames_written"], want, "{report}");
    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::RGBA);
    let file = std::fs::File::open(&gif_path).expect("the GIF exists");
    let mut decoder = options.read_info(file).expect("a GIF header");
    assert_eq!((decoder.width(), decoder.height()), (160, 120));
    let mut frames = Vec::new();
    while let Some(frame) = decoder.read_next_frame().expect("a GIF frame") {
        assert_eq!((frame.width, frame.height, frame.delay), (160, 120, 4));
        let rgb: Vec<u8> = frame
            .buffer
            .chunks(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect();
        frames.push(rgb);
    }
    assert_eq!(frames.len(), want);
    check_frames(&frames, "GIF");
}

#[test]
fn an_mp4_render_has_every_frame_and_decodes() {
    let Some((tmp, run)) =
        trained_run_if_rendering("an_mp4_render_has_every_frame_and_decodes", "render-mp4")
    else {
        return;
    };
    let want = expected_frames(&run);
    let mp4 = tmp.path().join("episodes.mp4");
    let report = render(&run, &mp4);
    assert_eq!(report["frames_written"], want, "{report}");
    let probe = Command::new("ffprobe")
        .args(["-v", "error", "-count_frames", "-show_entries"])
        .args([
            "stream=nb_read_frames,width,height,r_frame_rate",
            "-of",
            "json",
        ])
        .arg(&mp4)
        .output()
        .expect("ffprobe (scripts/setup.sh installs ffmpeg)");
    let info: serde_json::Value = serde_json::from_slice(&probe.stdout).expect("ffprobe JSON");
    let stream = &info["streams"][0];
    assert_eq!(
        (stream["width"].as_u64(), stream["height"].as_u64()),
        (Some(160), Some(120))
    );
    assert_eq!(stream["r_frame_rate"], "25/1");
    assert_eq!(stream["nb_read_frames"], want.to_string());
    let raw = Command::new("ffmpeg")
        .args(["-v", "error", "-i"])
        .arg(&mp4)
        .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
        .output()
        .expect("ffmpeg decodes");
    assert!(raw.status.success());
    let frames: Vec<Vec<u8>> = raw
        .stdout
        .chunks(160 * 120 * 3)
        .map(<[u8]>::to_vec)
        .collect();
    assert_eq!(frames.len(), want);
    check_frames(&frames, "MP4");
}

#[test]
fn bad_render_arguments_are_usage_errors_and_write_nothing() {
    let Some((tmp, run)) = trained_run_if_rendering(
        "bad_render_arguments_are_usage_errors_and_write_nothing",
        "render-bad",
    ) else {
        return;
    };
    let model = format!("{run}/model.safetensors");
    for (args, message) in [
        (vec!["--out", "x.gif", "--model", &model], "pass --task"),
        (
            vec!["--out", "x.gif", "--model", &model, "--task", "Ant"],
            "trained on",
        ),
        (vec!["--out", "x.avi"], ".mp4 or .gif"),
        (vec!["--out", "x.mp4", "--width", "161"], "even"),
        (vec!["--out", "x.gif", "--episodes", "0"], "--episodes"),
        (
            vec!["--out", "x.gif", "--width", "4000"],
            "offscreen buffer",
        ),
    ] {
        let out_dir = tmp.path().join("videos");
        std::fs::create_dir_all(&out_dir).expect("dir");
        let mut full = vec!["render"];
        if !args.contains(&"--model") {
            full.extend(["--run", &run]);
        }
        let file = out_dir.join(args[1]);
        let file_s = file.to_str().expect("utf8").to_string();
        full.extend(["--out", &file_s]);
        full.extend(&args[2..]);
        let out = orchestrator(&full);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(message), "{args:?}: {err}");
        let left: Vec<_> = std::fs::read_dir(&out_dir).expect("dir").collect();
        assert!(left.is_empty(), "{args:?} left {left:?}");
    }
}

/// Without ffmpeg (a PATH that has none), an MP4 render, `up --video-every` and the resume of a
/// run that records videos fail before anything starts, with the command that installs
/// rendering's packages; nothing is written.
/// A GIF needs no ffmpeg and still renders.
#[test]
fn without_ffmpeg_mp4_videos_fail_at_once_naming_the_install_command() {
    let Some((tmp, run)) = trained_run_if_rendering(
        "without_ffmpeg_mp4_videos_fail_at_once_naming_the_install_command",
        "render-no-ffmpeg",
    ) else {
        return;
    };
    let empty = tmp.path().join("empty-path");
    std::fs::create_dir_all(&empty).expect("dir");
    let hint = format!(
        "apt-get install -y {}",
        include_str!("../../scripts/render-packages.txt").trim()
    );
    let without_ffmpeg = |args: &[&str]| {
        Command::new(bin("orchestrator"))
            .args(args)
            .env("PATH", &empty)
            .output()
            .expect("run orchestrator")
    };
    let mp4 = tmp.path().join("x.mp4");
    let out = without_ffmpeg(&[
        "render",
        "--run",
        &run,
        "--out",
        mp4.to_str().expect("utf8"),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains("ffmpeg") && err.contains(&hint), "{err}");
    assert!(!mp4.exists());

    let run_dir = tmp.path().join("video-run");
    let dir_s = run_dir.to_str().expect("utf8");
    let args = [
        "up",
        "--task",
        "InvertedPendulum",
        "--total-steps",
        "2048",
        "--video-every",
        "1",
    ];
    let out = without_ffmpeg(&[&args[..], &["--run-dir", dir_s]].concat());
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains(&hint), "{err}");
    assert!(
        !run_dir.exists(),
        "a refused up wrote {}",
        run_dir.display()
    );

    // A run that records videos, resumed where ffmpeg is gone: refused before anything starts.
    let videos = tmp.path().join("videos-run");
    let videos_s = videos.to_str().expect("utf8");
    let name = format!("no-ffmpeg-{}", std::process::id());
    let first = [
        &args[..],
        &["--actors", "1", "--name", &name, "--run-dir", videos_s],
    ]
    .concat();
    let out = orchestrator(&first);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let metrics = std::fs::read_to_string(videos.join(protocol::run_dir::METRICS)).expect("rows");
    let out = without_ffmpeg(&["up", "--resume", videos_s, "--total-steps", "4096"]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{err}");
    assert!(err.contains(&hint), "{err}");
    let after = std::fs::read_to_string(videos.join(protocol::run_dir::METRICS)).expect("rows");
    assert_eq!(metrics, after, "a refused resume wrote to metrics.csv");

    let gif = tmp.path().join("x.gif");
    let gif_s = gif.to_str().expect("utf8");
    let out = without_ffmpeg(&[
        "render", "--run", &run, "--out", gif_s, "--width", "64", "--height", "64",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(gif.is_file());
}
