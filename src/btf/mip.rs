//! MIP levels (paper §6: "we prefilter the BTF part in the spatial domain using a simple
//! box filter and use MIP-mapping").
//!
//! The levels are derived from the compressed weights, not compressed separately. The
//! reconstruction `Σ_k W[x,k]·C[(c,l),k] + M[(c,l)]` is linear in W and the mean is the
//! same for every texel, so box-filtering W gives exactly the box-filtered
//! reconstruction: level ℓ+1's texel is the mean of a 2 × 2 block of level ℓ. The
//! components and the mean are shared by all levels; a level costs only its weights
//! (all levels together add a third to level 0's weights). Compressing each level
//! anew would fit a basis per level at eight times the component storage, for data
//! that is the same signal, averaged.

/// Side of level `level` for a level-0 side of `texels`: halved per level, at least 1.
pub fn level_side(texels: u32, level: u32) -> u32 {
    (texels >> level.min(31)).max(1)
}

/// The number of levels down to a 1 × 1 level.
pub fn full_chain(texels: u32) -> u32 {
    let mut levels = 1;
    while level_side(texels, levels - 1) > 1 {
        levels += 1;
    }
    levels
}

/// One 2 × 2 box step of a `side × side` field of `k`-vectors (row-major, k fastest).
/// An odd side drops its last row and column.
pub fn box_reduce(values: &[f32], side: usize, k: usize) -> Vec<f32> {
    let half = (side / 2).max(1);
    let mut out = vec![0f32; half * half * k];
    if side == 1 {
        out.copy_from_slice(&values[..k]);
        return out;
    }
    for y in 0..half {
        for x in 0..half {
            let o = &mut out[(y * half + x) * k..(y * half + x + 1) * k];
            for (dy, dx) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
                let i = ((2 * y + dy) * side + 2 * x + dx) * k;
                for (a, b) in o.iter_mut().zip(&values[i..i + k]) {
                    *a += 0.25 * b;
                }
            }
        }
    }
    out
}

/// All levels of a level-0 field: level 0 first.
pub fn pyramid(level0: &[f32], texels: u32, levels: u32, k: usize) -> Vec<Vec<f32>> {
    let mut out = vec![level0.to_vec()];
    for l in 1..levels {
        let side = level_side(texels, l - 1) as usize;
        let next = box_reduce(&out[(l - 1) as usize], side, k);
        out.push(next);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chain_and_box_mean() {
        assert_eq!(full_chain(128), 8);
        assert_eq!(full_chain(1), 1);
        assert_eq!(level_side(128, 7), 1);
        let v: Vec<f32> = (0..16).map(|i| i as f32).collect();
        let p = pyramid(&v, 4, 3, 1);
        assert_eq!(p[1], vec![2.5, 4.5, 10.5, 12.5]);
        assert_eq!(p[2], vec![7.5]);
    }
}
