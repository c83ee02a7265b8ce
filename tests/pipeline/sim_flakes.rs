//! The flake field's spatial mean equals the paint's glitter lobes (the fit's truth).

use paintdome::dome::sim::flakes::FlakeField;
use paintdome::dome::sim::{SimConfig, SimScene};
use paintdome::geometry::direction_from_spherical;
use paintdome::model::{FlakeStatistics, Paint};
use paintdome::rig::Rig;

/// Averaged over a 128×128-texel patch (1.2 cm × 1.2 cm, the paper's BTF patch) and over
/// a spread of light and view directions, the flake mean matches the glitter lobes
/// within 1 %, for every preset.
#[test]
fn flake_mean_matches_the_glitter_lobes_within_one_percent() {
    for (name, seed) in Paint::PRESETS.iter().flat_map(|n| (1..=3).map(move |s| (*n, s))) {
        let paint = Paint::preset(name).unwrap();
        // A 2.4 cm field (the generator is the one the simulator uses for the 6.5 cm
        // sample) keeps the test fast; the patch is its central quarter.
        let field = FlakeField::generate(&paint, 0.024, seed).unwrap();
        let patch = [-0.006, 0.006];
        let (mut flake_sum, mut lobe_sum, mut ratio_sum, mut n) = (0.0, 0.0, 0.0, 0);
        // Light and view on a grid over θ ≤ 75°: many distinct internal half vectors,
        // each selecting a different set of flakes.
        for ti in [0.0, 15.0, 30.0, 45.0, 60.0, 75.0] {
            for pi in (0..6).map(|k| k as f64 * 60.0) {
                for to in [0.0, 11.0, 23.5, 37.5, 52.5, 67.5] {
                    for po in (0..12).map(|k| k as f64 * 30.0 + 7.0) {
                        let wi = direction_from_spherical(ti, pi).into_inner();
                        let wo = direction_from_spherical(to, po).into_inner();
                        let lobes = paint.glitter_intensity(&wi, &wo);
                        let mean = field.region_mean(patch, patch, &wi, &wo);
                        flake_sum += mean;
                        lobe_sum += lobes;
                        ratio_sum += mean / lobes;
                        n += 1;
                    }
                }
            }
        }
        let ratio_of_sums = flake_sum / lobe_sum;
        let mean_ratio = ratio_sum / n as f64;
        println!(
            "{name}: {} flakes, {n} direction pairs, Σflake/Σlobe = {ratio_of_sums:.4}, mean ratio = {mean_ratio:.4}",
            field.flakes().len()
        );
        assert!(
            (ratio_of_sums - 1.0).abs() < 0.01,
            "{name}: Σ ratio {ratio_of_sums}"
        );
        assert!((mean_ratio - 1.0).abs() < 0.01, "{name}: mean ratio {mean_ratio}");
    }
}

/// A paint file without `[flakes]`, as `paintdome fit` writes one, is simulated with the
/// documented default flakes, and its truth says which: the glitter lobes the truth lists
/// are the flakes' mean, and they are in the rendered image.
#[test]
fn a_paint_without_flakes_is_rendered_with_the_default_flakes() {
    let preset = Paint::preset("silver-metallic").unwrap();
    let bare = Paint {
        name: "no-flakes".into(),
        flakes: None,
        ..preset
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("no-flakes.toml");
    std::fs::write(&path, bare.to_toml()).unwrap();
    let paint = Paint::load(&path).unwrap();
    assert_eq!(paint.flakes, None);
    assert_eq!(paint.glitter_lobes().len(), 3);

    let rig = Rig::load(&crate::support::repo("rigs/mini-dome.toml")).unwrap();
    let config = SimConfig {
        seed: 2,
        resolution: (64, 48),
        supersample: 1,
        ..SimConfig::default()
    };
    let scene = SimScene::new(rig.clone(), &paint, config.clone());
    assert_eq!(scene.truth.paint.flakes, Some(FlakeStatistics::default()));
    assert_eq!(scene.truth.paint.lobes, paint.lobes);
    assert!(scene.truth.to_toml().contains("[paint.flakes]"));
    let field = scene.flakes.as_ref().expect("flakes realise the glitter lobes");
    assert_eq!(field.stats, FlakeStatistics::default());

    // The flakes' mean over a 1.2 cm patch is the glitter lobes of the truth.
    let patch = [-0.006, 0.006];
    let (mut flake_sum, mut lobe_sum) = (0.0, 0.0);
    for ti in [0.0, 20.0, 40.0, 60.0] {
        for to in [5.0, 25.0, 45.0, 65.0] {
            for po in [0.0, 90.0, 180.0, 270.0].map(|p: f64| p + 13.0) {
                let wi = direction_from_spherical(ti, 0.0).into_inner();
                let wo = direction_from_spherical(to, po).into_inner();
                flake_sum += field.region_mean(patch, patch, &wi, &wo);
                lobe_sum += scene.truth.paint.glitter_intensity(&wi, &wo);
            }
        }
    }
    let ratio = flake_sum / lobe_sum;
    println!(
        "default flakes: {} flakes, Σflake/Σlobe = {ratio:.4}",
        field.flakes().len()
    );
    assert!((ratio - 1.0).abs() < 0.02, "Σflake/Σlobe {ratio}");

    // The rendered frame holds them: brighter than the paint without its glitter lobes,
    // by about the glitter lobes' share.
    let gloss_only = Paint {
        lobes: vec![*paint.gloss_lobe().unwrap()],
        ..paint.clone()
    };
    let plain = SimScene::new(rig, &gloss_only, config);
    let mean = |s: &SimScene| {
        let img = s.radiance(0, 1, 0).unwrap();
        img.pixels
            .iter()
            .map(|p| f64::from(p[0] + p[1] + p[2]))
            .sum::<f64>()
            / img.pixels.len() as f64
    };
    let (with, without) = (mean(&scene), mean(&plain));
    println!("camera 0, flash 1: mean radiance {with:.4e} with the glitter lobes, {without:.4e} without");
    assert!(
        with > 1.1 * without,
        "the glitter lobes are missing: {with} vs {without}"
    );
}
