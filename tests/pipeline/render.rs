//! Rendering (§6): sampling pdfs, the MIS estimator against brute force, variance of the
//! strategies, patch synthesis without tiling, determinism, files, the pipeline stage, the
//! filtered background, the studio's mirror images, and triangle meshes.

use std::f64::consts::PI;

use nalgebra::Vector3;
use rand::Rng;

use paintdome::geometry::direction_from_spherical;
use paintdome::model::{Paint, cosine_pdf, sample_cosine};
use paintdome::render::bsdf::{PaintBsdf, mip_level, mip_levels};
use paintdome::render::integrator::ShadingPoint;
use paintdome::render::shapes::PinholeCamera;
use paintdome::render::{
    self, EnvironmentMap, FlakeLayer, LobeSampler, NoFlakes, PatchMap, ProceduralFlakes, RenderOptions,
    ResponseCurve, Scene, Shape, Strategy, SunSky, TriangleMesh,
};

/// An orthonormal frame with `axis` as z.
fn frame(axis: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let a = if axis.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let t = axis.cross(&a).normalize();
    (t, axis.cross(&t), *axis)
}

/// Directions about `axis` parametrised by (s, φ) with θ = π s³ (dense near the axis, to
/// resolve the sharpest gloss lobes); returns the direction and its solid-angle weight per
/// unit (s, φ) area.
fn adapted(axis: &Vector3<f64>, s: f64, phi: f64) -> (Vector3<f64>, f64) {
    let (t, b, n) = frame(axis);
    let theta = PI * s * s * s;
    let d = theta.sin() * (phi.cos() * t + phi.sin() * b) + theta.cos() * n;
    (d, theta.sin() * 3.0 * PI * s * s)
}

/// ∫ pdf dω over the sphere in the adapted parametrisation (midpoint rule).
fn integrate_about(axis: &Vector3<f64>, f: impl Fn(&Vector3<f64>) -> f64) -> f64 {
    let (ns, nphi) = (3000, 256);
    let mut sum = 0.0;
    for i in 0..ns {
        let s = (i as f64 + 0.5) / ns as f64;
        for j in 0..nphi {
            let phi = (j as f64 + 0.5) / nphi as f64 * 2.0 * PI;
            let (d, w) = adapted(axis, s, phi);
            sum += f(&d) * w;
        }
    }
    sum / ns as f64 * 2.0 * PI / nphi as f64
}

/// ∫ pdf dω over the sphere for a reflection pdf, which peaks at the mirror direction and
/// has an integrable 1/|ω_o·h| singularity at ω_i = −ω_o: a partition of unity splits the
/// integrand between two parametrisations dense at each point.
fn integrate_sphere(omega_o: &Vector3<f64>, pdf: impl Fn(&Vector3<f64>) -> f64) -> f64 {
    let m = mirror(omega_o);
    let back = -omega_o;
    let w_mirror = |d: &Vector3<f64>| {
        let (d1, d2) = ((d - m).norm_squared(), (d - back).norm_squared());
        if d1 + d2 > 0.0 { d2 / (d1 + d2) } else { 0.5 }
    };
    integrate_about(&m, |d| pdf(d) * w_mirror(d)) + integrate_about(&back, |d| pdf(d) * (1.0 - w_mirror(d)))
}

fn mirror(wo: &Vector3<f64>) -> Vector3<f64> {
    Vector3::new(-wo.x, -wo.y, wo.z)
}

#[test]
fn every_sampling_pdf_integrates_to_one() {
    for name in Paint::PRESETS {
        let paint = Paint::preset(name).unwrap();
        let sampler = LobeSampler::new(&paint);
        for theta_o in [5.0, 40.0, 75.0] {
            let wo = direction_from_spherical(theta_o, 30.0).into_inner();
            for (k, lobe) in paint.lobes.iter().enumerate() {
                let total = integrate_sphere(&wo, |wi| lobe.pdf_omega_i(&wo, wi));
                eprintln!(
                    "{name}: θo {theta_o}°, lobe {k} (m = {}): ∫p = {total:.5}",
                    lobe.m
                );
                assert!(
                    (total - 1.0).abs() < 5e-3,
                    "{name} lobe {k} θo {theta_o}: {total}"
                );
            }
            let total = integrate_sphere(&wo, |wi| sampler.pdf(&wo, wi));
            eprintln!("{name}: θo {theta_o}°, mixture: ∫p = {total:.5}");
            assert!((total - 1.0).abs() < 5e-3, "{name} mixture θo {theta_o}: {total}");
        }
    }
    let total = integrate_about(&Vector3::z(), cosine_pdf);
    eprintln!("cosine: ∫p = {total:.5}");
    assert!((total - 1.0).abs() < 1e-3);
    // The environment pdf, by the map's own pixels (exact quadrature of a step function).
    let env = EnvironmentMap::sun_and_sky(256, &SunSky::default());
    let (w, h) = (env.width, env.height);
    let mut total = 0.0;
    let sub = 4;
    for y in 0..h * sub {
        for x in 0..w * sub {
            let (u, v) = (
                (x as f64 + 0.5) / (w * sub) as f64,
                (y as f64 + 0.5) / (h * sub) as f64,
            );
            let d = EnvironmentMap::direction(u, v);
            total += env.pdf(&d) * (PI * v).sin() * (2.0 * PI / (w * sub) as f64) * (PI / (h * sub) as f64);
        }
    }
    eprintln!("environment (sun and sky, {w}×{h}): ∫p = {total:.5}");
    assert!((total - 1.0).abs() < 5e-3, "{total}");
}

/// Chi-square statistic of `counts` against `expected`, merging bins with fewer than 5
/// expected into one; returns (χ², degrees of freedom).
fn chi_square(counts: &[f64], expected: &[f64]) -> (f64, usize) {
    let (mut chi2, mut dof) = (0.0, 0usize);
    let (mut rest_c, mut rest_e) = (0.0, 0.0);
    for (c, e) in counts.iter().zip(expected) {
        if *e < 5.0 {
            rest_c += c;
            rest_e += e;
        } else {
            chi2 += (c - e) * (c - e) / e;
            dof += 1;
        }
    }
    if rest_e >= 5.0 {
        chi2 += (rest_c - rest_e) * (rest_c - rest_e) / rest_e;
        dof += 1;
    }
    (chi2, dof.saturating_sub(1))
}

/// A χ² bound that a correct sampler exceeds with probability ≈ 10⁻⁴.
fn chi2_bound(dof: usize) -> f64 {
    dof as f64 + 5.0 * (2.0 * dof as f64).sqrt()
}

#[test]
fn sampled_directions_match_their_pdfs_chi_square() {
    let mut rng = paintdome::render::Scene::<NoFlakes>::pixel_rng(7, 0);
    let (nsb, nphib) = (16usize, 12usize);
    let n_samples = 200_000;
    for name in Paint::PRESETS {
        let paint = Paint::preset(name).unwrap();
        let sampler = LobeSampler::new(&paint);
        for theta_o in [10.0, 60.0] {
            let wo = direction_from_spherical(theta_o, -50.0).into_inner();
            let axis = mirror(&wo);
            let (t, b, n) = frame(&axis);
            let bin_of = |d: &Vector3<f64>| {
                let theta = d.dot(&n).clamp(-1.0, 1.0).acos();
                let s = (theta / PI).cbrt();
                let mut phi = d.dot(&b).atan2(d.dot(&t));
                if phi < 0.0 {
                    phi += 2.0 * PI;
                }
                let i = ((s * nsb as f64) as usize).min(nsb - 1);
                let j = ((phi / (2.0 * PI) * nphib as f64) as usize).min(nphib - 1);
                i * nphib + j
            };
            let mut counts = vec![0.0; nsb * nphib];
            for _ in 0..n_samples {
                let (wi, _) = sampler.sample(&wo, [rng.random(), rng.random(), rng.random()]);
                counts[bin_of(&wi)] += 1.0;
            }
            // Expected counts: the pdf integrated over each bin (sub-sampled midpoint rule).
            let (sub_s, sub_phi) = (200, 24);
            let mut expected = vec![0.0; nsb * nphib];
            for i in 0..nsb {
                for j in 0..nphib {
                    let mut sum = 0.0;
                    for a in 0..sub_s {
                        let s = (i as f64 + (a as f64 + 0.5) / sub_s as f64) / nsb as f64;
                        for c in 0..sub_phi {
                            let phi =
                                (j as f64 + (c as f64 + 0.5) / sub_phi as f64) / nphib as f64 * 2.0 * PI;
                            let (d, w) = adapted(&axis, s, phi);
                            sum += sampler.pdf(&wo, &d) * w;
                        }
                    }
                    let area = (1.0 / nsb as f64 / sub_s as f64) * (2.0 * PI / nphib as f64 / sub_phi as f64);
                    expected[i * nphib + j] = sum * area * n_samples as f64;
                }
            }
            let (chi2, dof) = chi_square(&counts, &expected);
            eprintln!(
                "{name}: θo {theta_o}°: χ² = {chi2:.1} with {dof} dof (bound {:.1})",
                chi2_bound(dof)
            );
            assert!(chi2 < chi2_bound(dof), "{name} θo {theta_o}: χ² {chi2} dof {dof}");
        }
    }
    // Cosine sampling on its own.
    let mut counts = vec![0.0; 64];
    for _ in 0..n_samples {
        let d = sample_cosine([rng.random(), rng.random()]);
        let i = ((d.z * d.z * 8.0) as usize).min(7);
        let mut phi = d.y.atan2(d.x);
        if phi < 0.0 {
            phi += 2.0 * PI;
        }
        counts[i * 8 + ((phi / (2.0 * PI) * 8.0) as usize).min(7)] += 1.0;
    }
    // P(cos² θ ∈ bin) is uniform for the cosine pdf: cos² θ = 1 − u.
    let expected = vec![n_samples as f64 / 64.0; 64];
    let (chi2, dof) = chi_square(&counts, &expected);
    eprintln!("cosine: χ² = {chi2:.1} with {dof} dof");
    assert!(chi2 < chi2_bound(dof));
    // The environment sampler, in 16×8 blocks of the map.
    let env = EnvironmentMap::sun_and_sky(128, &SunSky::default());
    let (bw, bh) = (16usize, 8usize);
    let mut counts = vec![0.0; bw * bh];
    for _ in 0..n_samples {
        let (d, _) = env.sample([rng.random(), rng.random()]);
        let (u, v) = EnvironmentMap::coordinates(&d);
        counts[((v * bh as f64) as usize).min(bh - 1) * bw + ((u * bw as f64) as usize).min(bw - 1)] += 1.0;
    }
    let mut expected = vec![0.0; bw * bh];
    let sub = 8;
    for y in 0..env.height * sub {
        for x in 0..env.width * sub {
            let (u, v) = (
                (x as f64 + 0.5) / (env.width * sub) as f64,
                (y as f64 + 0.5) / (env.height * sub) as f64,
            );
            let dw =
                (PI * v).sin() * (2.0 * PI / (env.width * sub) as f64) * (PI / (env.height * sub) as f64);
            let p = env.pdf(&EnvironmentMap::direction(u, v)) * dw;
            expected[((v * bh as f64) as usize).min(bh - 1) * bw + ((u * bw as f64) as usize).min(bw - 1)] +=
                p * n_samples as f64;
        }
    }
    let (chi2, dof) = chi_square(&counts, &expected);
    eprintln!(
        "environment: χ² = {chi2:.1} with {dof} dof (bound {:.1})",
        chi2_bound(dof)
    );
    assert!(chi2 < chi2_bound(dof));
}

struct Fixture {
    shape: Shape,
    camera: PinholeCamera,
    env: EnvironmentMap,
    sampler: LobeSampler,
    map: PatchMap,
}

impl Fixture {
    fn new(paint: &str, env: EnvironmentMap, size: u32) -> Fixture {
        let shape = Shape::sphere();
        Fixture {
            camera: PinholeCamera::framing(&shape, size, size),
            shape,
            env,
            sampler: LobeSampler::new(&Paint::preset(paint).unwrap()),
            map: PatchMap::default_for(3, 128).unwrap(),
        }
    }

    fn scene<'a, F: FlakeLayer>(&'a self, flakes: &'a F) -> Scene<'a, F> {
        Scene {
            shape: &self.shape,
            camera: &self.camera,
            env: &self.env,
            sampler: &self.sampler,
            flakes,
            patch_map: &self.map,
        }
    }
}

/// Mean and standard error (per channel) of `n` samples at one shading point.
fn mean_and_se<F: FlakeLayer>(
    scene: &Scene<'_, F>,
    sp: &ShadingPoint,
    bsdf: &PaintBsdf<'_, F>,
    strategy: Strategy,
    n: usize,
    seed: u64,
) -> ([f64; 3], [f64; 3]) {
    let mut rng = Scene::<F>::pixel_rng(seed, 1);
    let (mut s, mut s2) = ([0.0; 3], [0.0; 3]);
    for _ in 0..n {
        let v = scene.estimate(sp, bsdf, strategy, &mut rng);
        for k in 0..3 {
            s[k] += v[k];
            s2[k] += v[k] * v[k];
        }
    }
    let nf = n as f64;
    let mean = s.map(|v| v / nf);
    let se = std::array::from_fn(|k| ((s2[k] / nf - mean[k] * mean[k]).max(0.0) / (nf - 1.0)).sqrt());
    (mean, se)
}

#[test]
fn mis_matches_brute_force_under_a_constant_environment() {
    for name in Paint::PRESETS {
        let fx = Fixture::new(name, EnvironmentMap::constant([1.0, 1.0, 1.0]), 64);
        let flakes = ProceduralFlakes::for_paint(&Paint::preset(name).unwrap(), 5);
        for (label, scene_flakes) in [("no flakes", false), ("synthetic flakes", true)] {
            for (px, py) in [(32.5, 32.5), (20.5, 41.5), (50.5, 30.5)] {
                let (mis, uh) = if scene_flakes {
                    let scene = fx.scene(&flakes);
                    let sp = scene.shading_point(px, py).expect("the pixel sees the sphere");
                    let bsdf = scene.bsdf(&sp);
                    (
                        mean_and_se(&scene, &sp, &bsdf, Strategy::Mis, 100_000, 1),
                        mean_and_se(&scene, &sp, &bsdf, Strategy::UniformHemisphere, 2_000_000, 2),
                    )
                } else {
                    let scene = fx.scene(&NoFlakes);
                    let sp = scene.shading_point(px, py).expect("the pixel sees the sphere");
                    let bsdf = scene.bsdf(&sp);
                    (
                        mean_and_se(&scene, &sp, &bsdf, Strategy::Mis, 100_000, 1),
                        mean_and_se(&scene, &sp, &bsdf, Strategy::UniformHemisphere, 2_000_000, 2),
                    )
                };
                for k in 0..3 {
                    let se = (mis.1[k].powi(2) + uh.1[k].powi(2)).sqrt();
                    let z = (mis.0[k] - uh.0[k]) / se;
                    if k == 1 {
                        eprintln!(
                            "{name}, {label}, pixel ({px}, {py}), G: MIS {:.5} ± {:.5} (1e5 samples), uniform {:.5} ± {:.5} (2e6): z = {z:+.2}",
                            mis.0[k], mis.1[k], uh.0[k], uh.1[k]
                        );
                    }
                    assert!(z.abs() < 4.0, "{name} {label} ({px}, {py}) channel {k}: z = {z}");
                }
            }
        }
    }
}

#[test]
fn mis_has_lower_variance_than_either_strategy_on_the_sun_and_sky() {
    let size = 24u32;
    for name in Paint::PRESETS {
        let fx = Fixture::new(name, EnvironmentMap::sun_and_sky(512, &SunSky::default()), size);
        let scene = fx.scene(&NoFlakes);
        let mut var = [0.0f64; 3];
        let mut pixels = 0;
        for y in 0..size {
            for x in 0..size {
                let Some(sp) = scene.shading_point(f64::from(x) + 0.5, f64::from(y) + 0.5) else {
                    continue;
                };
                let bsdf = scene.bsdf(&sp);
                pixels += 1;
                for (s, strategy) in [Strategy::Mis, Strategy::BrdfOnly, Strategy::EnvOnly]
                    .into_iter()
                    .enumerate()
                {
                    let mut rng = Scene::<NoFlakes>::pixel_rng(11, u64::from(y * size + x));
                    let n = 256;
                    let (mut m, mut m2) = (0.0, 0.0);
                    for _ in 0..n {
                        let v = scene.estimate(&sp, &bsdf, strategy, &mut rng);
                        let l = render::tonemap::luminance(v.map(|c| c as f32));
                        m += l;
                        m2 += l * l;
                    }
                    let mean = m / n as f64;
                    var[s] += (m2 / n as f64 - mean * mean) * n as f64 / (n - 1) as f64;
                }
            }
        }
        let var = var.map(|v| v / pixels as f64);
        eprintln!(
            "{name}: per-sample luminance variance over {pixels} pixels of a {size}×{size} sphere, sun and sky: MIS {:.4e}, BRDF-only {:.4e} ({:.1}×), env-only {:.4e} ({:.1}×); at equal cost (MIS takes 2 samples): BRDF-only/2 {:.4e}, env-only/2 {:.4e}",
            var[0],
            var[1],
            var[1] / var[0],
            var[2],
            var[2] / var[0],
            var[1] / 2.0,
            var[2] / 2.0
        );
        assert!(var[0] < var[1] && var[0] < var[2], "{name}: {var:?}");
    }
}

/// Normalised autocorrelation of a square image at lag (dx, 0), wrap-around.
fn autocorrelation_x(img: &[f64], side: usize, dx: usize) -> f64 {
    let mean = img.iter().sum::<f64>() / img.len() as f64;
    let var = img.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>();
    let mut c = 0.0;
    for y in 0..side {
        for x in 0..side {
            c += (img[y * side + x] - mean) * (img[y * side + (x + dx) % side] - mean);
        }
    }
    c / var
}

fn synthesise(map: &PatchMap, source: &[f64], side: usize) -> Vec<f64> {
    let n = map.source_texels as usize;
    let mut out = vec![0.0; side * side];
    for y in 0..side {
        for x in 0..side {
            let (src, k) = map.sources([x as i64, y as i64]);
            out[y * side + x] = src[..k]
                .iter()
                .map(|s| s.weight * source[s.texel[1] as usize * n + s.texel[0] as usize])
                .sum();
        }
    }
    out
}

#[test]
fn synthesis_shows_no_peak_at_the_tiling_period() {
    let paint = Paint::preset("silver-metallic").unwrap();
    let flakes = ProceduralFlakes::for_paint(&paint, 9);
    let source = flakes.intensity_image(&direction_from_spherical(4.0, 0.0).into_inner());
    let side = 1024;
    let tiled = synthesise(&PatchMap::tiling(128), &source, side);
    let synth = synthesise(&PatchMap::default_for(4, 128).unwrap(), &source, side);
    // Background: lags away from 16 and 128 multiples.
    let background = |img: &[f64]| {
        let lags = [37usize, 53, 71, 90, 101, 117, 139, 150, 171, 183];
        let v: Vec<f64> = lags.iter().map(|&l| autocorrelation_x(img, side, l)).collect();
        let mean = v.iter().sum::<f64>() / v.len() as f64;
        let sd = (v.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / v.len() as f64).sqrt();
        (mean, sd)
    };
    for (label, img) in [("plain tiling", &tiled), ("patch synthesis", &synth)] {
        let (bg, sd) = background(img);
        let at = |l| autocorrelation_x(img, side, l);
        eprintln!(
            "{label} (1024×1024 texels): autocorrelation at lag 16: {:.4}, 32: {:.4}, 128: {:.4}, 256: {:.4}; background {bg:.4} ± {sd:.4}",
            at(16),
            at(32),
            at(128),
            at(256)
        );
    }
    let (bg, sd) = background(&synth);
    let noise = 5.0 * sd.max(2.0 / side as f64);
    for lag in [16, 32, 128, 256] {
        let a = autocorrelation_x(&synth, side, lag);
        assert!(
            (a - bg).abs() < noise.max(0.02),
            "synthesis peaks at lag {lag}: {a} vs {bg} ± {sd}"
        );
    }
    assert!(autocorrelation_x(&tiled, side, 128) > 0.99);
    assert!(autocorrelation_x(&tiled, side, 256) > 0.99);
}

#[test]
fn patch_map_is_deterministic_and_round_trips() {
    let a = PatchMap::default_for(42, 128).unwrap();
    let b = PatchMap::default_for(42, 128).unwrap();
    let c = PatchMap::default_for(43, 128).unwrap();
    assert_eq!(a, b);
    assert_ne!(a.offsets, c.offsets);
    let back = PatchMap::from_json(&a.to_json()).unwrap();
    assert_eq!(back, a);
    let mut bad = a.clone();
    bad.offsets[7] = [127, 0];
    let e = PatchMap::from_json(&bad.to_json()).unwrap_err().to_string();
    assert!(e.contains("offset 7"), "{e}");
    // Weights' squares sum to 1, inside patches and in the seams.
    for d in [[0i64, 0], [1, 15], [15, 16], [-3, 40], [17, 17]] {
        let (s, n) = a.sources(d);
        let sum: f64 = s[..n].iter().map(|s| s.weight * s.weight).sum();
        assert!((sum - 1.0).abs() < 1e-12, "{d:?}: {sum}");
        assert!(s[..n].iter().all(|s| s.texel[0] < 128 && s.texel[1] < 128));
    }
}

#[test]
fn mip_level_follows_the_footprint() {
    let texel = 0.012 / 128.0;
    assert_eq!(mip_level(0.5 * texel, texel, 4), 0);
    assert_eq!(mip_level(2.0 * texel, texel, 4), 1);
    assert_eq!(mip_level(4.1 * texel, texel, 4), 2);
    assert_eq!(mip_level(100.0 * texel, texel, 4), 3);
    // On the image: the rim of the sphere (grazing) has larger footprints than the centre,
    // and a smaller image (farther in pixel terms) larger ones.
    let fx = Fixture::new("silver-metallic", EnvironmentMap::constant([1.0; 3]), 512);
    let scene = fx.scene(&NoFlakes);
    let centre = scene.shading_point(256.5, 256.5).unwrap();
    let rim = scene.shading_point(256.5, 40.5).unwrap();
    eprintln!(
        "footprint at 512×512: centre {:.3} mm (level {}), near the rim {:.3} mm (level {})",
        centre.footprint_m * 1e3,
        mip_level(centre.footprint_m, texel, 4),
        rim.footprint_m * 1e3,
        mip_level(rim.footprint_m, texel, 4)
    );
    assert!(rim.footprint_m > 2.0 * centre.footprint_m);
}

/// A flake layer whose every texel of level l holds (l + 1)·0.01 sr⁻¹ in each channel.
struct LevelRamp;

impl FlakeLayer for LevelRamp {
    fn texels(&self) -> u32 {
        128
    }
    fn levels(&self) -> u32 {
        4
    }
    fn patch_size_m(&self) -> f64 {
        0.012
    }
    fn eval_directions(&self, _: [u32; 2], level: u32, _: &Vector3<f64>, _: &Vector3<f64>) -> [f32; 3] {
        [(level + 1) as f32 * 0.01; 3]
    }
}

/// Trilinear MIP filtering: the flake term follows λ = log₂(footprint/texel) linearly
/// between levels (no step where the nearest level changes) and stops at the last level.
#[test]
fn mip_levels_blend_linearly_with_the_footprint() {
    let texel = 0.012 / 128.0;
    assert_eq!(mip_levels(0.5 * texel, texel, 4), (0, 0, 0.0));
    let (l0, l1, t) = mip_levels(2f64.powf(1.25) * texel, texel, 4);
    assert_eq!((l0, l1), (1, 2));
    assert!((t - 0.25).abs() < 1e-12, "{t}");
    assert_eq!(mip_levels(100.0 * texel, texel, 4), (3, 3, 0.0));
    let paint = Paint::preset("silver-metallic").unwrap();
    let sampler = LobeSampler::new(&paint);
    let map = PatchMap::default_for(1, 128).unwrap();
    let (wi, wo) = (
        direction_from_spherical(30.0, 0.0).into_inner(),
        direction_from_spherical(40.0, 180.0).into_inner(),
    );
    let base = paint.eval_rgb(&wi, &wo)[1];
    let flake_term = |lambda: f64| {
        let b = PaintBsdf::at(
            &sampler,
            &LevelRamp,
            &map,
            [0.0031, 0.0047],
            2f64.powf(lambda) * texel,
        );
        b.eval(&wi, &wo)[1] - base
    };
    let at_zero = flake_term(0.0);
    assert!(at_zero > 0.0);
    let mut worst = 0.0_f64;
    for i in 0..=24 {
        let lambda = f64::from(i) * 0.125;
        // A level-l texel holds (l + 1)·c, so the blend holds (λ + 1)·c.
        let ratio = flake_term(lambda) / at_zero;
        worst = worst.max((ratio - (1.0 + lambda)).abs());
    }
    eprintln!("trilinear MIP blend: worst deviation from (1 + λ) over λ ∈ [0, 3]: {worst:.2e}");
    assert!(worst < 1e-6, "{worst}");
    // Beyond the last level the term stays at level 3's.
    assert!((flake_term(5.0) / at_zero - 4.0).abs() < 1e-6);
}

#[test]
fn renders_are_deterministic_per_seed_and_files_round_trip() {
    let paint = Paint::preset("green-blue-flip-flop").unwrap();
    let flakes = ProceduralFlakes::for_paint(&paint, 1);
    let map = PatchMap::default_for(1, 128).unwrap();
    let env = EnvironmentMap::sun_and_sky(256, &SunSky::default());
    let opts = RenderOptions {
        width: 48,
        height: 40,
        spp: 4,
        ..RenderOptions::default()
    };
    let a = render::render(&paint, &flakes, &map, &env, &Shape::panel(), &opts).unwrap();
    let b = render::render(&paint, &flakes, &map, &env, &Shape::panel(), &opts).unwrap();
    assert_eq!(a.rgb, b.rgb);
    let c = render::render(
        &paint,
        &flakes,
        &map,
        &env,
        &Shape::panel(),
        &RenderOptions {
            seed: 2,
            ..opts.clone()
        },
    )
    .unwrap();
    assert_ne!(a.rgb, c.rgb);
    assert!(
        a.mask.iter().filter(|m| **m).count() > 200,
        "the panel fills part of the image"
    );

    let dir = tempfile::tempdir().unwrap();
    let files = render::write_preview(
        &a,
        &ResponseCurve::default(),
        Some(2.0),
        &dir.path().join("p.png"),
    )
    .unwrap();
    let png = image::open(&files.png).unwrap().to_rgb8();
    assert_eq!(png.dimensions(), (48, 40));
    let back = EnvironmentMap::load(&files.exr).unwrap();
    assert_eq!((back.width, back.height), (48, 40));
    assert_eq!(back.rgb, a.rgb);
    env.save(&dir.path().join("sky.exr")).unwrap();
    let sky = EnvironmentMap::load(&dir.path().join("sky.exr")).unwrap();
    assert_eq!(sky.rgb, env.rgb);
    let e = EnvironmentMap::load(&dir.path().join("p.png"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("p.png"), "{e}");
}

#[test]
fn tone_curve_inverts_the_inverse_response() {
    let curve = ResponseCurve::default();
    for z in [0usize, 10, 64, 128, 200, 255] {
        let x = curve.channels[1].h[z];
        assert_eq!(usize::from(curve.code(1, x)), z);
    }
    assert_eq!(curve.code(0, 10.0), 255);
    assert_eq!(curve.code(0, -1.0), 0);
}

#[test]
fn preview_stage_renders_a_fitted_session() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("fit")).unwrap();
    let e = render::preview_stage(dir.path()).unwrap_err().to_string();
    assert!(e.contains("paint.toml"), "{e}");
    let paint = Paint::preset("specular-blue").unwrap();
    std::fs::write(dir.path().join("fit/paint.toml"), paint.to_toml()).unwrap();
    let summary = render::preview_stage(dir.path()).unwrap();
    eprintln!("{summary}");
    assert!(summary.contains("homogeneous model only"));
    let png = image::open(dir.path().join("preview/preview.png"))
        .unwrap()
        .to_rgb8();
    assert_eq!(png.dimensions(), (256, 256));
    assert!(dir.path().join("preview/preview.exr").exists());
    // The sphere is blue: in the middle of the image, B dominates R.
    let p = png.get_pixel(128, 150);
    assert!(p[2] > p[0], "{p:?}");
}

#[test]
fn tone_curve_reads_a_camera_response_from_a_radiometric_calibration() {
    use paintdome::radiometry::calibration::{
        CALIBRATION_FORMAT_VERSION, CALIBRATION_KIND, CameraFit, FitSummary, InverseResponseTables,
        IsoCalibration, LoopSettings,
    };
    use paintdome::radiometry::{CameraCalibration, RadiometricCalibration};
    // Camera 3: a linear response with a black offset, h(z) = 0.02 + z/255; camera 5: a
    // square-law response, h(z) = (z/255)².
    let camera = |id: u16, h: &dyn Fn(f64) -> f64| {
        let t: Vec<f64> = (0..256).map(|z| h(f64::from(z) / 255.0)).collect();
        CameraCalibration {
            id,
            serial: format!("S{id}"),
            inverse_response: InverseResponseTables {
                r: t.clone(),
                g: t.clone(),
                b: t,
            },
            iso: vec![IsoCalibration {
                iso: 50,
                gain: 1.0,
                gain_standard_error: 0.0,
                black_level: [0.0; 3],
                black_code: [0.0; 3],
            }],
            fit: CameraFit {
                samples: 0,
                observations: 0,
                rms_codes: 0.0,
                standards_located: 0,
                standard_pixels: Vec::new(),
                registration_residual_px: 0.0,
                uncalibrated_channels: Vec::new(),
            },
        }
    };
    let cal = RadiometricCalibration {
        format_version: CALIBRATION_FORMAT_VERSION,
        kind: CALIBRATION_KIND.into(),
        rig: "test".into(),
        software: "test".into(),
        created: "2026-01-01T00:00:00Z".into(),
        source_session: "none".into(),
        loops: vec![LoopSettings {
            index: 0,
            flash_quantity: 0,
            iso: 50,
        }],
        cameras: vec![camera(3, &|x| 0.02 + x), camera(5, &|x| x * x)],
        flashes: Vec::new(),
        fit: FitSummary {
            iterations: 0,
            converged: true,
            last_change: 0.0,
            last_change_standard_errors: 0.0,
            max_code: 250,
            noise_floor_codes: 3.0,
            smoothness: 0.0,
        },
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("radiometric.toml");
    cal.save(&path).unwrap();
    let linear = ResponseCurve::from_calibration(&path, None).unwrap();
    assert!(linear.source.contains("camera 3"), "{}", linear.source);
    // Normalised to h(0) = 0, h(255) = 1: linear x maps to code 255·x.
    assert_eq!(linear.code(0, 102.0 / 255.0), 102);
    assert_eq!(linear.code(2, 51.3 / 255.0), 51);
    let square = ResponseCurve::from_calibration(&path, Some(5)).unwrap();
    assert_eq!(square.code(1, (128.0f64 / 255.0).powi(2)), 128);
    let e = ResponseCurve::from_calibration(&path, Some(9))
        .unwrap_err()
        .to_string();
    assert!(e.contains("radiometric.toml") && e.contains('9'), "{e}");
}

/// Camera rays that miss the shape see the map bilinearly filtered: across a sharp edge
/// between two map pixels the background ramps through intermediate values, where the
/// nearest-pixel lookup would show a step one image pixel wide.
#[test]
fn background_is_filtered_between_map_pixels() {
    // 16 × 8 map: value 1 in columns 4–11, 0 elsewhere.
    // The framing camera looks along +y (φ = 90°), the edge between columns 3 and 4;
    // its ~23° horizontal field spans about one map pixel on either side.
    let (w, h) = (16, 8);
    let rgb = (0..w * h)
        .map(|i| {
            let v = if (4..12).contains(&(i % w)) { 1.0 } else { 0.0 };
            [v; 3]
        })
        .collect();
    let env = EnvironmentMap::new(w, h, rgb).unwrap();
    let paint = Paint::preset("silver-metallic").unwrap();
    let map = PatchMap::default_for(1, 128).unwrap();
    let opts = RenderOptions {
        width: 32,
        height: 32,
        spp: 4,
        ..RenderOptions::default()
    };
    let image = render::render(&paint, &NoFlakes, &map, &env, &Shape::sphere(), &opts).unwrap();
    // The top and bottom rows: the sphere fills the middle 85 % of the image height.
    let rows = [0usize, 1, 30, 31];
    assert!(rows.iter().all(|y| (0..32).all(|x| !image.mask[y * 32 + x])));
    let (mut between, mut total) = (0usize, 0usize);
    for &y in &rows {
        let mut last = f32::INFINITY;
        for x in 0..32 {
            let v = image.rgb[y * 32 + x][1];
            total += 1;
            between += usize::from(v > 0.05 && v < 0.95);
            // The ramp falls from left (φ > 90°, bright) to right.
            assert!(v <= last + 0.02, "row {y}: {v} after {last}");
            last = v;
        }
    }
    let fraction = between as f64 / total as f64;
    eprintln!(
        "background across a sharp map edge: {:.0} % of {total} pixels between 5 % and 95 % (nearest lookup: ≈ 1 column of 32)",
        100.0 * fraction
    );
    assert!(fraction > 0.6, "{fraction}");
}

/// Under the studio's softboxes the clear coat of specular-blue (gloss lobe k_s 0.030,
/// 0.42 % at normal incidence) shows mirror images of the lights that stand out from its
/// diffuse and glitter reflection, which it does not do for the sky's clouds.
#[test]
fn specular_blue_mirrors_the_studio_lights() {
    let paint = Paint::preset("specular-blue").unwrap();
    let mut matte = paint.clone();
    matte.lobes.last_mut().unwrap().k_s = 0.0;
    let map = PatchMap::default_for(1, 128).unwrap();
    let opts = RenderOptions {
        width: 64,
        height: 64,
        spp: 16,
        ..RenderOptions::default()
    };
    let mut fractions = Vec::new();
    for (name, env) in [
        ("studio", EnvironmentMap::studio(1024, &render::Studio::default())),
        ("sky", EnvironmentMap::sun_and_sky(1024, &SunSky::default())),
    ] {
        let with = render::render(&paint, &NoFlakes, &map, &env, &Shape::sphere(), &opts).unwrap();
        let without = render::render(&matte, &NoFlakes, &map, &env, &Shape::sphere(), &opts).unwrap();
        let lum = |c: [f32; 3]| render::tonemap::luminance(c);
        let ratios: Vec<f64> = (0..with.rgb.len())
            .filter(|&i| with.mask[i])
            .map(|i| lum(with.rgb[i]) / lum(without.rgb[i]).max(1e-12))
            .collect();
        let over = |k: f64| ratios.iter().filter(|r| **r > k).count() as f64 / ratios.len() as f64;
        eprintln!(
            "specular-blue, {name}: of {} sphere pixels, {:.1} % are over 2× and {:.1} % over 5× as bright as without the gloss lobe",
            ratios.len(),
            100.0 * over(2.0),
            100.0 * over(5.0)
        );
        fractions.push((over(2.0), over(5.0)));
    }
    // The lights' mirror images: about 1 % of the sphere (the lights cover ~0.2 sr), at
    // least twice what the sky's sun and clouds leave, some over 5× their surroundings.
    let (studio, sky) = (fractions[0], fractions[1]);
    assert!(
        studio.0 > 0.006 && studio.0 > 2.0 * sky.0 && studio.1 > 0.001,
        "{fractions:?}"
    );
}

#[test]
fn ray_triangle_hits_match_analytic_answers() {
    use paintdome::render::mesh::intersect_triangle;
    let (a, b, c) = (
        Vector3::new(0.0, 0.0, 0.0),
        Vector3::new(1.0, 0.0, 0.0),
        Vector3::new(0.0, 1.0, 0.0),
    );
    let down = Vector3::new(0.0, 0.0, -1.0);
    let (t, b1, b2) = intersect_triangle(&Vector3::new(0.2, 0.3, 2.0), &down, [&a, &b, &c], 0.0).unwrap();
    assert!((t - 2.0).abs() < 1e-12 && (b1 - 0.2).abs() < 1e-12 && (b2 - 0.3).abs() < 1e-12);
    // Outside (b1 + b2 > 1), behind the origin, parallel.
    assert!(intersect_triangle(&Vector3::new(0.6, 0.6, 1.0), &down, [&a, &b, &c], 0.0).is_none());
    assert!(intersect_triangle(&Vector3::new(0.2, 0.2, -1.0), &down, [&a, &b, &c], 0.0).is_none());
    assert!(intersect_triangle(&Vector3::new(0.2, 0.2, 1.0), &Vector3::x(), [&a, &b, &c], 0.0).is_none());
    // Oblique: from (0, 0, 1) towards (0.25, 0.25, 0), distance √(1 + 1/8).
    let d = Vector3::new(0.25, 0.25, -1.0).normalize();
    let (t, ..) = intersect_triangle(&Vector3::new(0.0, 0.0, 1.0), &d, [&a, &b, &c], 0.0).unwrap();
    assert!((t - (1.125f64).sqrt()).abs() < 1e-12);

    // A mesh of that triangle with vertex normals and texture coordinates (u along x).
    let tilt = Vector3::new(0.0, 0.3, 1.0).normalize();
    let mesh = TriangleMesh::new(
        vec![a, b, c],
        vec![Vector3::z(), Vector3::z(), tilt],
        vec![[0.0, 0.0], [2.0, 0.0], [0.0, 2.0]],
        vec![[0, 1, 2]],
    )
    .unwrap();
    let hit = mesh.intersect(&Vector3::new(0.2, 0.3, 2.0), &down, 1e-9).unwrap();
    assert!((hit.t - 2.0).abs() < 1e-12);
    assert!((hit.geometric_normal - Vector3::z()).norm() < 1e-12);
    // Shading normal: 0.5·z + 0.2·z + 0.3·tilt, normalised.
    let expect = (Vector3::z() * 0.7 + tilt * 0.3).normalize();
    assert!((hit.normal - expect).norm() < 1e-12, "{:?}", hit.normal);
    assert!(hit.tangent.dot(&hit.normal).abs() < 1e-12);
    assert!(
        hit.tangent.x > 0.99,
        "the tangent follows ∂P/∂u: {:?}",
        hit.tangent
    );
    // uv (0.4, 0.6) × |∂P/∂u| = |∂P/∂v| = 0.5 metres per uv unit.
    assert!((hit.surface_m[0] - 0.2).abs() < 1e-12 && (hit.surface_m[1] - 0.3).abs() < 1e-12);
    // From below: the geometric normal faces the ray's origin.
    let up = mesh
        .intersect(&Vector3::new(0.2, 0.3, -1.0), &Vector3::z(), 1e-9)
        .unwrap();
    assert!((up.geometric_normal + Vector3::z()).norm() < 1e-12 && up.normal.z < 0.0);

    // Occlusion: a second triangle 1 m above the first blocks straight up, not sideways.
    let lid = TriangleMesh::new(
        vec![
            a,
            b,
            c,
            a + Vector3::z() - Vector3::new(1.0, 1.0, 0.0),
            b * 3.0 + Vector3::z(),
            c * 3.0 + Vector3::z(),
        ],
        vec![],
        vec![],
        vec![[0, 1, 2], [3, 4, 5]],
    )
    .unwrap();
    let hit = lid.intersect(&Vector3::new(0.2, 0.3, 0.5), &down, 1e-9).unwrap();
    assert!((hit.t - 0.5).abs() < 1e-12);
    assert!(lid.occluded(&hit, &Vector3::z()));
    assert!(!lid.occluded(&hit, &Vector3::new(1.0, 0.0, 0.05).normalize()));
}

/// Closest hits through the BVH equal a brute-force loop over every triangle.
#[test]
fn bvh_finds_the_same_hits_as_brute_force() {
    use paintdome::render::mesh::intersect_triangle;
    let mesh = TriangleMesh::rounded_body();
    let mut rng = Scene::<NoFlakes>::pixel_rng(5, 0);
    let mut hits = 0;
    for _ in 0..300 {
        let o = Vector3::new(rng.random_range(-0.3..0.3), -0.4, rng.random_range(-0.2..0.2));
        let target = Vector3::new(
            rng.random_range(-0.12..0.12),
            rng.random_range(-0.05..0.05),
            rng.random_range(-0.05..0.05),
        );
        let d = (target - o).normalize();
        let brute = mesh
            .triangles
            .iter()
            .filter_map(|t| {
                let [p, q, r] = t.map(|i| &mesh.positions[i as usize]);
                intersect_triangle(&o, &d, [p, q, r], 1e-9).map(|h| h.0)
            })
            .fold(f64::INFINITY, f64::min);
        match mesh.intersect(&o, &d, 1e-9) {
            Some(h) => {
                hits += 1;
                assert!((h.t - brute).abs() < 1e-12, "{} vs {brute}", h.t);
            }
            None => assert!(brute.is_infinite()),
        }
    }
    eprintln!(
        "BVH against brute force: {hits} of 300 rays hit {} triangles, all alike",
        mesh.triangles.len()
    );
    assert!(hits > 100);
}

/// A smooth UV-sphere mesh renders like the analytic sphere: same silhouette, same
/// shading within the faceting error.
#[test]
fn mesh_sphere_renders_close_to_the_analytic_sphere() {
    let paint = Paint::preset("silver-metallic").unwrap();
    let env = EnvironmentMap::sun_and_sky(512, &SunSky::default());
    let map = PatchMap::default_for(1, 128).unwrap();
    let opts = RenderOptions {
        width: 48,
        height: 48,
        spp: 16,
        ..RenderOptions::default()
    };
    let mesh = TriangleMesh::uv_sphere(Vector3::zeros(), 0.05, 128, 64);
    let (c, r) = mesh.bounding_sphere();
    assert!(c.norm() < 1e-12 && (r - 0.05).abs() < 1e-12);
    // Hits against the analytic sphere: distance within the facets' sagitta, normals close.
    let sphere = Shape::sphere();
    let mesh_shape = Shape::Mesh(std::sync::Arc::new(mesh));
    let (mut worst_t, mut worst_n) = (0.0f64, 0.0f64);
    let eye = Vector3::new(0.0, -0.3, 0.02);
    for i in 0..400 {
        let d = (Vector3::new(
            0.045 * (f64::from(i % 20) / 9.5 - 1.0),
            0.0,
            0.045 * (f64::from(i / 20) / 9.5 - 1.0),
        ) - eye)
            .normalize();
        let (Some(a), Some(b)) = (
            sphere.intersect(&eye, &d, 1e-9),
            mesh_shape.intersect(&eye, &d, 1e-9),
        ) else {
            continue;
        };
        worst_t = worst_t.max(0.05 - b.point.norm());
        assert!(b.point.norm() <= 0.05 + 1e-12 && b.t >= a.t - 1e-12);
        worst_n = worst_n.max(a.normal.angle(&b.normal).to_degrees());
    }
    let sagitta = 0.05 * (1.0 - (PI / 64.0).cos());
    eprintln!(
        "mesh sphere (16384 triangles) against the sphere: hit points at most {worst_t:.2e} m inside (sagitta {sagitta:.2e}), normals within {worst_n:.3}°"
    );
    assert!(worst_t <= sagitta && worst_n < 0.5);

    let a = render::render(&paint, &NoFlakes, &map, &env, &sphere, &opts).unwrap();
    let b = render::render(&paint, &NoFlakes, &map, &env, &mesh_shape, &opts).unwrap();
    let both: Vec<usize> = (0..a.rgb.len()).filter(|&i| a.mask[i] && b.mask[i]).collect();
    let either = (0..a.rgb.len()).filter(|&i| a.mask[i] || b.mask[i]).count();
    let lum = |c: [f32; 3]| render::tonemap::luminance(c);
    let mean =
        |img: &render::RenderedImage| both.iter().map(|&i| lum(img.rgb[i])).sum::<f64>() / both.len() as f64;
    let (ma, mb) = (mean(&a), mean(&b));
    let mut rel: Vec<f64> = both
        .iter()
        .map(|&i| (lum(a.rgb[i]) - lum(b.rgb[i])).abs() / ma)
        .collect();
    rel.sort_by(f64::total_cmp);
    let median = rel[rel.len() / 2];
    eprintln!(
        "mesh sphere against sphere, 48×48, 16 spp: silhouettes overlap {}/{either} pixels; mean luminance {ma:.4} vs {mb:.4} ({:+.2} %); per-pixel |difference| median {:.2} % of the mean",
        both.len(),
        100.0 * (mb / ma - 1.0),
        100.0 * median
    );
    assert!(both.len() as f64 > 0.98 * either as f64);
    assert!((mb / ma - 1.0).abs() < 0.01 && median < 0.01);
}

/// The shipped OBJ is the generated rounded body, reads with its normals and texture
/// coordinates, and renders; a broken OBJ is refused with its path named.
#[test]
fn shipped_rounded_body_reads_and_renders() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shapes/rounded-body.obj");
    let made = TriangleMesh::rounded_body();
    if std::env::var_os("PAINTDOME_WRITE_SHAPES").is_some() {
        std::fs::write(&path, made.to_obj()).unwrap();
    }
    let read = TriangleMesh::load_obj(&path).unwrap();
    // The reader may renumber vertices: compare triangle by triangle.
    assert_eq!(read.triangles.len(), made.triangles.len());
    assert_eq!(read.normals.len(), read.positions.len());
    assert_eq!(read.uvs.len(), read.positions.len());
    let mut worst = [0.0f64; 3];
    for (a, b) in read.triangles.iter().zip(&made.triangles) {
        for (&i, &j) in a.iter().zip(b) {
            let (i, j) = (i as usize, j as usize);
            worst[0] = worst[0].max((read.positions[i] - made.positions[j]).norm());
            worst[1] = worst[1].max((read.normals[i] - made.normals[j]).norm());
            worst[2] = worst[2]
                .max((read.uvs[i][0] - made.uvs[j][0]).abs() + (read.uvs[i][1] - made.uvs[j][1]).abs());
        }
    }
    assert!(worst[0] < 1e-6 && worst[1] < 1e-4 && worst[2] < 1e-4, "{worst:?}");
    let shape = Shape::named(path.to_str().unwrap()).unwrap();
    let paint = Paint::preset("green-blue-flip-flop").unwrap();
    let image = render::render(
        &paint,
        &NoFlakes,
        &PatchMap::default_for(1, 128).unwrap(),
        &EnvironmentMap::studio(512, &render::Studio::default()),
        &shape,
        &RenderOptions {
            width: 48,
            height: 32,
            spp: 4,
            ..RenderOptions::default()
        },
    )
    .unwrap();
    let covered = image.mask.iter().filter(|m| **m).count();
    eprintln!(
        "rounded body ({} triangles): covers {covered} of 1536 pixels",
        read.triangles.len()
    );
    assert!(covered > 150);
    assert!(
        image
            .rgb
            .iter()
            .all(|c| c.iter().all(|v| v.is_finite() && *v >= 0.0))
    );

    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.obj");
    std::fs::write(&bad, "v 0 0 0\nv 1 0 0\nf 1 2 7\n").unwrap();
    let e = Shape::named(bad.to_str().unwrap()).unwrap_err().to_string();
    eprintln!("{e}");
    assert!(e.contains("bad.obj"), "{e}");
    let e = Shape::named("cube").unwrap_err().to_string();
    assert!(e.contains("cube"), "{e}");
}
