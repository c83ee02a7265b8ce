//! `paintdome bench …`: throughput of capture, rendering, HDR merge, fit, simulator, PTP
//! transfer and BTF compression, each on one line or a few.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::{Context, Result};
use clap::Subcommand;
use tokio::runtime::Runtime;

use paintdome::capture::storage::DiskStorage;
use paintdome::capture::{
    self, BackendSpec, CameraFailurePolicy, CaptureControl, CaptureEngine, EngineSettings, RunOutcome,
    Session,
};
use paintdome::dome::Dome;
use paintdome::dome::sim::{SimConfig, SimScene};
use paintdome::fit::{FitOptions, FitOutcome, FitReport};
use paintdome::model::Paint;
use paintdome::radiometry::merge::MergeBench;
use paintdome::rig::{self, Rig};

use super::parse_resolution;
use super::sim::SimArgs;

#[derive(Subcommand)]
pub enum BenchCommand {
    /// A full capture session: the engine's per-frame overhead against an instant fake
    /// backend (`--backend fake`), or the wall time on the simulated dome.
    Capture {
        /// The rig file (TOML).
        #[arg(long)]
        rig: PathBuf,
        /// `fake`: precomputed frames, no backend cost; `sim`: the simulated dome.
        #[arg(long, default_value = "fake", value_parser = ["fake", "sim"])]
        backend: String,
        /// Paint of the sim backend.
        #[arg(long, default_value = "silver-metallic")]
        paint: String,
        /// Frame size, WxH.
        #[arg(long, default_value = "64x64", value_parser = parse_resolution)]
        resolution: (u32, u32),
        /// Rays per pixel along each axis (sim).
        #[arg(long, default_value_t = 3)]
        supersample: u32,
        /// Session directory (must not exist); a temporary one if omitted.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Samples per second of the preview renderer (sun and sky, sphere, synthetic flakes).
    Render {
        /// A paint preset or paint file.
        #[arg(long, default_value = "silver-metallic")]
        paint: String,
        /// Image size, WxH.
        #[arg(long, default_value = "512x512", value_parser = parse_resolution)]
        size: (u32, u32),
        /// Paths per pixel.
        #[arg(long, default_value_t = 64)]
        spp: u32,
        /// `sky`, `studio` or a lat-long OpenEXR.
        #[arg(long, default_value = "sky")]
        env: String,
        /// `sphere`, `panel` or FILE.obj.
        #[arg(long, default_value = "sphere")]
        shape: String,
    },
    /// Megapixels per second of the HDR merge, and of OpenCV's MergeDebevec on the same
    /// 8-bit frames (`--opencv`: runs benches/hdr_opencv.py, which needs numpy and
    /// opencv-python-headless).
    Hdr {
        /// The session directory.
        session: PathBuf,
        /// The radiometric calibration; default SESSION/calibration/radiometric.toml.
        #[arg(long)]
        calibration: Option<PathBuf>,
        /// (camera, flash) groups to merge.
        #[arg(long, default_value_t = 40)]
        groups: usize,
        /// Passes over the groups.
        #[arg(long, default_value_t = 3)]
        repeat: usize,
        /// Worker threads.
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Also run the OpenCV comparison.
        #[arg(long)]
        opencv: bool,
    },
    /// Extraction + fit time on a Bonn-rig session with ideal radiometry (HDR written from
    /// the simulator's radiance for the pairs the sample sets use); exports the sample sets
    /// for `benches/fit_scipy.py`.
    Fit {
        /// The paint preset.
        #[arg(long, default_value = "green-blue-flip-flop")]
        paint: String,
        /// Frame size, WxH.
        #[arg(long, default_value = "128x96", value_parser = parse_resolution)]
        resolution: (u32, u32),
        /// Session directory (must not exist); a temporary one if omitted.
        #[arg(long)]
        out: Option<PathBuf>,
        /// Write the sample sets here (`samples.json` and raw f32 arrays).
        #[arg(long)]
        export: Option<PathBuf>,
        /// Then run `benches/fit_scipy.py` (numpy, scipy) on the exported sets.
        #[arg(long)]
        scipy: bool,
    },
    /// Frames per second of the simulated dome (render, sensor, PNG encoding).
    Sim {
        #[command(flatten)]
        sim: SimArgs,
        /// Shots to render (each is one frame per camera).
        #[arg(long, default_value_t = 2)]
        shots: u16,
    },
    /// PTP GetObject throughput: the session client over the in-memory loopback and over
    /// PTP/IP on 127.0.0.1, and `gphoto2 --get-file` of the same object from the same server.
    Ptp {
        /// Object sizes in MB (10^6 bytes).
        #[arg(long, value_delimiter = ',', default_value = "4,20")]
        sizes_mb: Vec<usize>,
        /// Downloads per size and path.
        #[arg(long, default_value_t = 3)]
        repeat: usize,
        /// The gphoto2 executable; `none` to skip it.
        #[arg(long, default_value = "gphoto2")]
        gphoto2: String,
        /// The rig whose positions the trigger-skew dome has.
        #[arg(long, default_value = "rigs/mini-dome.toml")]
        rig: PathBuf,
        /// Shots of the trigger-skew measurement; 0 skips it.
        #[arg(long, default_value_t = 20)]
        skew_shots: usize,
    },
    /// Per-view PCA at the Bonn size (synthetic flake-like matrices), against numpy.
    Btf {
        /// Views.
        #[arg(long, default_value_t = 151)]
        views: usize,
        /// Texels per view (rows).
        #[arg(long, default_value_t = 16384)]
        texels: usize,
        /// Components.
        #[arg(long, default_value_t = 25)]
        components: usize,
        /// Views on which every method is timed.
        #[arg(long, default_value_t = 4)]
        method_views: usize,
        /// The numpy script; `none` to skip it.
        #[arg(long, default_value = "benches/btf_numpy.py")]
        numpy: String,
        /// The Python interpreter.
        #[arg(long, default_value = "python3")]
        python: String,
    },
}

/// `paintdome bench …`.
pub fn bench(command: BenchCommand) -> Result<ExitCode> {
    match command {
        BenchCommand::Capture {
            rig,
            backend,
            paint,
            resolution,
            supersample,
            out,
        } => capture(&rig, &backend, &paint, resolution, supersample, out),
        BenchCommand::Render {
            paint,
            size,
            spp,
            env,
            shape,
        } => render(&paint, size, spp, &env, &shape),
        BenchCommand::Hdr {
            session,
            calibration,
            groups,
            repeat,
            threads,
            opencv,
        } => hdr(&session, calibration, groups, repeat, threads, opencv),
        BenchCommand::Fit {
            paint,
            resolution,
            out,
            export,
            scipy,
        } => fit(&paint, resolution, out, export, scipy),
        BenchCommand::Sim { sim, shots } => sim_frames(&sim, shots),
        BenchCommand::Ptp {
            sizes_mb,
            repeat,
            gphoto2,
            rig,
            skew_shots,
        } => ptp(sizes_mb, repeat, gphoto2, &rig, skew_shots),
        BenchCommand::Btf {
            views,
            texels,
            components,
            method_views,
            numpy,
            python,
        } => btf(views, texels, components, method_views, numpy, python),
    }
}

/// `paintdome bench capture`: one session on the fake or the simulated dome, timed, and
/// the bytes it wrote.
fn capture(
    rig: &Path,
    backend: &str,
    paint: &str,
    resolution: (u32, u32),
    supersample: u32,
    out: Option<PathBuf>,
) -> Result<ExitCode> {
    let rig = Rig::load(rig)?;
    let dir =
        out.unwrap_or_else(|| std::env::temp_dir().join(format!("paintdome-bench-{}", std::process::id())));
    let spec = BackendSpec::Sim {
        seed: 1,
        resolution: [resolution.0, resolution.1],
        supersample,
    };
    let manifest = capture::new_manifest(rig, paint, "bench", spec, CameraFailurePolicy::Stop);
    let session = Session::create(&dir, manifest)?;
    let settings = capture::settings_for(&session.manifest);
    let frames = session.plan.frame_count();
    let runtime = Runtime::new()?;
    let start = std::time::Instant::now();
    let outcome = if backend == "fake" {
        let dome = paintdome::dome::fake::FakeDome::precomputed(
            session.plan.camera_count,
            resolution.0,
            resolution.1,
        );
        run_engine(&runtime, dome, session, settings)?
    } else {
        let dome = capture::sim_dome_for(&session.manifest)?;
        run_engine(&runtime, dome, session, settings)?
    };
    let bytes = dir_bytes(&dir);
    let secs = start.elapsed().as_secs_f64();
    println!(
        "capture bench: backend {backend}, {}x{}: {frames} frames ({:?}) in {secs:.1} s = {:.1} frames/s, {:.3} ms/frame, {:.1} MB written, under {}",
        resolution.0,
        resolution.1,
        outcome,
        frames as f64 / secs,
        secs * 1e3 / frames as f64,
        bytes as f64 / 1e6,
        dir.display()
    );
    Ok(ExitCode::SUCCESS)
}

/// Captures the whole session on `dome`, to disk.
fn run_engine<D: Dome + 'static>(
    runtime: &Runtime,
    dome: D,
    session: Session,
    settings: EngineSettings,
) -> Result<RunOutcome> {
    let mut engine = CaptureEngine::new(
        Arc::new(dome),
        Arc::new(DiskStorage::new()),
        session,
        settings,
        CaptureControl::default(),
    );
    Ok(runtime.block_on(engine.run())?)
}

/// The bytes of the files under `dir`, recursively.
fn dir_bytes(dir: &Path) -> u64 {
    let mut total = 0;
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            match e.metadata() {
                Ok(m) if m.is_dir() => stack.push(e.path()),
                Ok(m) => total += m.len(),
                Err(_) => {}
            }
        }
    }
    total
}

/// `paintdome bench render`: the preview renderer with synthetic flakes.
fn render(paint: &str, size: (u32, u32), spp: u32, env_name: &str, shape_name: &str) -> Result<ExitCode> {
    use paintdome::render::{self, EnvironmentMap, PatchMap, ProceduralFlakes, RenderOptions, Shape};
    let paint = Paint::resolve(paint)?;
    let t_env = std::time::Instant::now();
    let env = EnvironmentMap::named(env_name, render::ENV_WIDTH)?;
    let env_s = t_env.elapsed().as_secs_f64();
    let shape = Shape::named(shape_name)?;
    let flakes = ProceduralFlakes::for_paint(&paint, 1);
    let map = PatchMap::default_for(1, 128)?;
    let opts = RenderOptions {
        width: size.0,
        height: size.1,
        spp,
        progress: true,
        ..RenderOptions::default()
    };
    let image = render::render(&paint, &flakes, &map, &env, &shape, &opts)?;
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!(
        "render bench: {} on {shape_name}, env {env_name} ({}x{}, built in {env_s:.2} s), synthetic flakes, load average {}",
        paint.name,
        env.width,
        env.height,
        load.split_whitespace().take(3).collect::<Vec<_>>().join(" ")
    );
    println!(
        "render bench: {} {}x{}, {} spp, {} threads: {:.2} s; {} shading samples = {:.3} M/s; {:.3} M pixel samples/s",
        paint.name,
        size.0,
        size.1,
        spp,
        rayon::current_num_threads(),
        image.seconds,
        image.paths,
        image.paths as f64 / image.seconds / 1e6,
        f64::from(size.0) * f64::from(size.1) * f64::from(spp) / image.seconds / 1e6
    );
    Ok(ExitCode::SUCCESS)
}

/// `paintdome bench hdr`: the merge on `threads` workers, then OpenCV on the same frames.
fn hdr(
    session: &Path,
    calibration: Option<PathBuf>,
    groups: usize,
    repeat: usize,
    threads: usize,
    opencv: bool,
) -> Result<ExitCode> {
    let calibration = calibration.unwrap_or_else(|| paintdome::radiometry::session_calibration_file(session));
    let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build()?;
    let b =
        pool.install(|| paintdome::radiometry::merge::bench_merge(session, &calibration, groups, repeat))?;
    let first = b.inputs.first().map_or(0, |g| g.2.len());
    println!(
        "hdr bench (paintdome): {} groups x {repeat}, {first} loops each, {threads} threads: {:.2} MP in {:.3} s = {:.2} MP/s",
        b.groups,
        b.pixels as f64 / 1e6,
        b.seconds,
        b.megapixels_per_second()
    );
    if opencv {
        hdr_opencv(&b, repeat, threads)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// Runs `benches/hdr_opencv.py` on the frames the merge bench read, listed in a file.
fn hdr_opencv(b: &MergeBench, repeat: usize, threads: usize) -> Result<()> {
    let list = std::env::temp_dir().join(format!("paintdome-hdr-bench-{}.txt", std::process::id()));
    let mut text = String::new();
    for (camera, flash, files) in &b.inputs {
        text.push_str(&format!("{camera} {flash}"));
        for (t, path) in files {
            text.push_str(&format!(" {t:e} {}", path.display()));
        }
        text.push('\n');
    }
    std::fs::write(&list, text).with_context(|| format!("writing {}", list.display()))?;
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/hdr_opencv.py");
    let status = std::process::Command::new("python3")
        .arg(&script)
        .arg(&list)
        .arg("--repeat")
        .arg(repeat.to_string())
        .arg("--threads")
        .arg(threads.to_string())
        .status()
        .with_context(|| format!("running python3 {}", script.display()))?;
    let _ = std::fs::remove_file(&list);
    if !status.success() {
        anyhow::bail!("{} failed: {status}", script.display());
    }
    Ok(())
}

/// `paintdome bench fit`: extraction and fit on an ideal Bonn-rig session; with
/// `--export` or `--scipy`, the sample sets written out (and SciPy run on them).
fn fit(
    paint: &str,
    resolution: (u32, u32),
    out: Option<PathBuf>,
    export: Option<PathBuf>,
    scipy: bool,
) -> Result<ExitCode> {
    use paintdome::fit::{ideal, samples};
    let truth = Paint::resolve(paint)?;
    let scene = SimScene::new(
        rig::bonn::bonn_dome_151(),
        &truth,
        SimConfig {
            seed: 3,
            resolution,
            supersample: 2,
            ..SimConfig::default()
        },
    );
    let tmp = tempfile_dir()?;
    let dir = out.unwrap_or_else(|| tmp.join("session"));
    let options = FitOptions {
        lobes: truth.lobes.len(),
        ..Default::default()
    };
    let cal = ideal::calibration_from_truth(&scene);
    let pairs = samples::planned_pairs(&scene.rig, &cal, &options.samples);
    let t = std::time::Instant::now();
    ideal::write_ideal_session(&dir, &scene, paint, &pairs, true)?;
    let render_s = t.elapsed().as_secs_f64();
    let outcome = paintdome::fit::fit_session(&dir, &options)?;
    println!(
        "fit bench: Bonn rig (151 cameras), {paint}, {}x{}, ideal radiometry ({} pairs rendered in {render_s:.1} s, not timed)",
        resolution.0,
        resolution.1,
        pairs.len()
    );
    print_fit_report(&outcome.report);
    if let Some(export) = export.or_else(|| scipy.then(|| tmp.join("samples"))) {
        export_samples(&export, &outcome, &options, scipy)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// The fit bench's times and sample sets.
fn print_fit_report(r: &FitReport) {
    println!(
        "  extraction {:.2} s + fit {:.2} s = {:.2} s (the paper: about 30 min); {} SR1 iterations in {} runs",
        r.extraction_seconds,
        r.fit_seconds,
        r.extraction_seconds + r.fit_seconds,
        r.iterations(),
        r.runs.len()
    );
    let step_s = |step: &str| {
        r.runs
            .iter()
            .filter(|x| x.step == step)
            .map(|x| x.seconds)
            .sum::<f64>()
    };
    println!(
        "  SR1 runs: diffuse+glitter steps {:.2} s, gloss steps {:.2} s",
        step_s("diffuse+glitter"),
        step_s("gloss")
    );
    println!(
        "  diffuse/glitter set: {} samples, mean |log| {:.5}; gloss set: {} samples, mean |log| {:.5}",
        r.diffuse_set.samples,
        r.diffuse_set.mean_abs_log_error,
        r.gloss_set.samples,
        r.gloss_set.mean_abs_log_error
    );
}

/// Writes the fit's sample sets to `export`; with `scipy`, runs `benches/fit_scipy.py`
/// on them with the same multi-start.
fn export_samples(export: &Path, outcome: &FitOutcome, options: &FitOptions, scipy: bool) -> Result<()> {
    paintdome::fit::report::export_samples(export, &outcome.sets, options.lobes)?;
    println!("  sample sets exported to {}", export.display());
    if scipy {
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/fit_scipy.py");
        let status = std::process::Command::new("python3")
            .arg(&script)
            .arg(export)
            .args(["--starts", &options.optimise.starts.to_string()])
            .args(["--rounds", &options.optimise.rounds.to_string()])
            .status()
            .with_context(|| format!("running python3 {}", script.display()))?;
        anyhow::ensure!(status.success(), "{} failed: {status}", script.display());
    }
    Ok(())
}

/// `paintdome bench sim`: frames per second of the simulated dome.
fn sim_frames(sim: &SimArgs, shots: u16) -> Result<ExitCode> {
    let scene = sim.scene()?;
    let r = scene.bench(shots)?;
    println!(
        "sim bench: rig {}, paint {}, {}x{}, supersample {}: {} frames in {:.2} s = {:.1} frames/s ({:.1} kB/frame PNG)",
        scene.rig.name,
        scene.truth.paint.name,
        sim.resolution.0,
        sim.resolution.1,
        sim.supersample,
        r.frames,
        r.seconds,
        r.frames_per_second(),
        r.encoded_bytes as f64 / r.frames as f64 / 1e3
    );
    Ok(ExitCode::SUCCESS)
}

/// `paintdome bench ptp`: GetObject throughput per size and path, then the trigger skew
/// (unless `skew_shots` is 0).
fn ptp(
    sizes_mb: Vec<usize>,
    repeat: usize,
    gphoto2: String,
    rig: &Path,
    skew_shots: usize,
) -> Result<ExitCode> {
    use paintdome::dome::ptp::bench::{BenchOptions, run};
    let scratch = tempfile_dir()?;
    let options = BenchOptions {
        sizes: sizes_mb.iter().map(|mb| mb * 1_000_000).collect(),
        repeat,
        gphoto2: (gphoto2 != "none").then_some(gphoto2),
        scratch: scratch.clone(),
    };
    let runtime = Runtime::new()?;
    let rows = runtime.block_on(run(&options))?;
    println!("GetObject throughput, best (mean) of {repeat}; gphoto2 timed as a whole process:");
    for r in &rows {
        println!(
            "  {:>3} MB  {:<9} {:>8.1} MB/s ({:.1} MB/s)  {:>8.1} ms",
            r.bytes / 1_000_000,
            r.path,
            r.best_mb_s(),
            r.mean_mb_s(),
            r.best.as_secs_f64() * 1e3
        );
    }
    std::fs::remove_dir_all(&scratch).ok();
    if skew_shots > 0 {
        trigger_skew(&runtime, rig, skew_shots)?;
    }
    Ok(ExitCode::SUCCESS)
}

/// The trigger skew of `shots` shots on a PTP dome with the rig's cameras, per path.
fn trigger_skew(runtime: &Runtime, rig: &Path, shots: usize) -> Result<()> {
    let rig = Rig::load(rig)?;
    let rows = runtime.block_on(paintdome::dome::ptp::bench::trigger_skew(&rig, shots))?;
    let ms = |d: std::time::Duration| d.as_secs_f64() * 1e3;
    println!(
        "Trigger skew, rig {} ({} cameras), {shots} shots: arm spread = first to last \
         InitiateOpenCapture confirmed; flash lead = last confirmation to the trigger:",
        rig.name,
        rig.cameras.len()
    );
    for r in &rows {
        let s = &r.summary;
        println!(
            "  {:<9} arm spread mean {:.3} ms, max {:.3} ms (latest C{:03}); flash lead min {:.3} ms; \
             flash confirmed within {:.3} ms; {:.1} ms per shot",
            r.path,
            ms(s.mean_arm_spread()),
            ms(s.max_arm_spread),
            s.max_arm_spread_latest.map_or(0, |c| c.0),
            ms(s.min_flash_lead.unwrap_or_default()),
            ms(s.max_flash_confirmation),
            ms(r.per_shot)
        );
    }
    Ok(())
}

/// `paintdome bench btf`: per-view PCA on synthetic matrices, and numpy's unless `none`.
fn btf(
    views: usize,
    texels: usize,
    components: usize,
    method_views: usize,
    numpy: String,
    python: String,
) -> Result<ExitCode> {
    let tmp = tempfile_dir()?;
    let report = paintdome::btf::bench::run(
        &paintdome::btf::bench::BenchOptions {
            views,
            texels,
            k: components,
            method_views,
            numpy_script: (numpy != "none").then(|| PathBuf::from(numpy)),
            python,
        },
        &tmp,
    )?;
    for line in report.lines {
        println!("{line}");
    }
    Ok(ExitCode::SUCCESS)
}

/// A fresh scratch directory for benchmark data under the system's temporary directory.
fn tempfile_dir() -> Result<PathBuf> {
    let dir = std::env::temp_dir().join(format!("paintdome-bench-{}", std::process::id()));
    if dir.exists() {
        std::fs::remove_dir_all(&dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    Ok(dir)
}
