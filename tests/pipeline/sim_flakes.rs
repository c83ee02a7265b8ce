//! The flake field's spatial mean equals the paint's glitter lobes (the fit's truth).

use paintdome::dome::sim::flakes::FlakeField;
use paintdome::geometry::direction_from_spherical;
use paintdome::model::Paint;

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
