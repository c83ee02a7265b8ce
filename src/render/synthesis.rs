//! Patch synthesis (§6): the measured flake patch (128×128 texels, 1.2 cm) is spread over an
//! arbitrarily large surface by copying random patches of about 16×16 texels.
//!
//! A [`PatchMap`] is the stored source→destination mapping: destination patch (i, j) of a
//! `grid × grid` layout copies the source square whose corner is `offsets[j·grid + i]`.
//! Beyond the grid the layout repeats (with the default 256×256 patches, every 4096 texels,
//! about 38 cm). The map is drawn from a seed, serialises to JSON, and a stored map renders
//! the same surface again (frame-to-frame coherence).
//!
//! Seams: patches overlap their neighbours by `overlap` texels, and inside the overlap band
//! the two (or, at corners, four) sources are blended with weights `w_k / √Σw_k²`. The flake
//! layer is a zero-mean residual, so these weights keep its variance (the glint contrast)
//! across a seam, where a plain average would dim it.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::RenderError;

/// The source→destination mapping of patch synthesis.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PatchMap {
    pub seed: u64,
    /// Texels per side of the measured patch.
    pub source_texels: u32,
    /// Texels per side of a copied patch.
    pub patch_texels: u32,
    /// Texels of blending overlap with each neighbour.
    pub overlap: u32,
    /// Destination patches per side.
    pub grid: u32,
    /// Source corner of each destination patch, row-major.
    pub offsets: Vec<[u32; 2]>,
}

/// One source texel of a destination texel, with its blend weight.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SourceTexel {
    pub texel: [u32; 2],
    pub weight: f64,
}

impl PatchMap {
    /// Draws a map from `seed`: every destination patch gets a uniformly random source
    /// corner such that the patch with its overlap stays inside the source.
    pub fn random(
        seed: u64,
        source_texels: u32,
        patch_texels: u32,
        overlap: u32,
        grid: u32,
    ) -> Result<PatchMap, RenderError> {
        let map = PatchMap {
            seed,
            source_texels,
            patch_texels,
            overlap,
            grid,
            offsets: Vec::new(),
        };
        map.check()?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (lo, hi) = (overlap, source_texels - patch_texels - overlap);
        let offsets = (0..grid * grid)
            .map(|_| [rng.random_range(lo..=hi), rng.random_range(lo..=hi)])
            .collect();
        Ok(PatchMap { offsets, ..map })
    }

    /// The default layout: 16-texel patches, 2 texels of overlap, 256×256 patches.
    pub fn default_for(seed: u64, source_texels: u32) -> Result<PatchMap, RenderError> {
        PatchMap::random(seed, source_texels, 16.min(source_texels / 2), 2, 256)
    }

    /// Plain tiling of the whole source (the artefact synthesis avoids): one patch of
    /// `source_texels`, no overlap.
    pub fn tiling(source_texels: u32) -> PatchMap {
        PatchMap {
            seed: 0,
            source_texels,
            patch_texels: source_texels,
            overlap: 0,
            grid: 1,
            offsets: vec![[0, 0]],
        }
    }

    fn check(&self) -> Result<(), RenderError> {
        let bad = |m: String| Err(RenderError::PatchMap(m));
        if self.patch_texels == 0 || self.grid == 0 {
            return bad("patch_texels and grid must be > 0".into());
        }
        if 2 * self.overlap >= self.patch_texels && self.overlap > 0 {
            return bad(format!(
                "overlap {} must be less than half the patch ({})",
                self.overlap, self.patch_texels
            ));
        }
        if self.patch_texels + 2 * self.overlap > self.source_texels {
            return bad(format!(
                "patch {} + 2×overlap {} exceeds the source ({} texels)",
                self.patch_texels, self.overlap, self.source_texels
            ));
        }
        Ok(())
    }

    /// Checks a loaded map: sizes, and every offset inside the source.
    pub fn validate(&self) -> Result<(), RenderError> {
        self.check()?;
        if self.offsets.len() != (self.grid * self.grid) as usize {
            return Err(RenderError::PatchMap(format!(
                "{} offsets for a {}×{} grid",
                self.offsets.len(),
                self.grid,
                self.grid
            )));
        }
        let hi = self.source_texels - self.patch_texels - self.overlap;
        if let Some((i, o)) = self
            .offsets
            .iter()
            .enumerate()
            .find(|(_, o)| o.iter().any(|&v| v < self.overlap || v > hi))
        {
            return Err(RenderError::PatchMap(format!(
                "offset {i} = {o:?} leaves the source"
            )));
        }
        Ok(())
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a patch map serialises")
    }

    pub fn from_json(text: &str) -> Result<PatchMap, RenderError> {
        let map: PatchMap = serde_json::from_str(text).map_err(|e| RenderError::PatchMap(e.to_string()))?;
        map.validate()?;
        Ok(map)
    }

    fn offset(&self, i: i64, j: i64) -> [i64; 2] {
        let g = i64::from(self.grid);
        let o = self.offsets[(j.rem_euclid(g) * g + i.rem_euclid(g)) as usize];
        [i64::from(o[0]), i64::from(o[1])]
    }

    /// Blend weights along one axis for destination coordinate `d`: (patch index, local
    /// coordinate, weight), one entry or two inside an overlap band.
    fn axis(&self, d: i64) -> [(i64, i64, f64); 2] {
        let p = i64::from(self.patch_texels);
        let o = i64::from(self.overlap);
        let cell = d.div_euclid(p);
        let local = d.rem_euclid(p);
        if o > 0 && local < o {
            // Band across the boundary with the previous patch: 2·o texels wide, centred on it.
            let w = (local as f64 + 0.5 + o as f64) / (2.0 * o as f64);
            [(cell, local, w), (cell - 1, local + p, 1.0 - w)]
        } else if o > 0 && local >= p - o {
            let w = (p - local) as f64 - 0.5 + o as f64;
            let w = w / (2.0 * o as f64);
            [(cell, local, w), (cell + 1, local - p, 1.0 - w)]
        } else {
            [(cell, local, 1.0), (cell, local, 0.0)]
        }
    }

    /// The source texels (level 0) of destination texel `d`, with weights whose squares
    /// sum to 1.
    pub fn sources(&self, d: [i64; 2]) -> ([SourceTexel; 4], usize) {
        let ax = self.axis(d[0]);
        let ay = self.axis(d[1]);
        let mut out = [SourceTexel {
            texel: [0, 0],
            weight: 0.0,
        }; 4];
        let mut n = 0;
        for &(ci, li, wi) in &ax {
            for &(cj, lj, wj) in &ay {
                let w = wi * wj;
                if w <= 0.0 {
                    continue;
                }
                let o = self.offset(ci, cj);
                let s = self.source_texels as i64;
                out[n] = SourceTexel {
                    texel: [
                        (o[0] + li).clamp(0, s - 1) as u32,
                        (o[1] + lj).clamp(0, s - 1) as u32,
                    ],
                    weight: w,
                };
                n += 1;
            }
        }
        let norm = out[..n].iter().map(|s| s.weight * s.weight).sum::<f64>().sqrt();
        out[..n].iter_mut().for_each(|s| s.weight /= norm);
        (out, n)
    }
}

/// Destination texel of a surface point: `surface_m` (metres) over the texel size.
pub fn destination_texel(surface_m: [f64; 2], texel_m: f64) -> [i64; 2] {
    [
        (surface_m[0] / texel_m).floor() as i64,
        (surface_m[1] / texel_m).floor() as i64,
    ]
}
