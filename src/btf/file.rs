//! The `.btf` file: the compressed flake BTF of one paint (format in README.md, "BTF
//! files"). Little-endian throughout.
//!
//! ```text
//! magic    8 bytes  "PDBTF\r\n\x1a"
//! version  u32      FORMAT_VERSION
//! hlen     u32      length of the header payload
//! header   hlen     (below)
//! hcrc     u32      CRC-32 of the header payload
//! view blocks, one per view, in header order:
//!   k        u32               components of this view
//!   eigen    k × f32           λ_j, descending
//!   mean     n × s             M_v[(c,l)], n = 3·lights, index 3·l + c
//!   comps    n × k × s         C_v[(c,l), j], row (c,l), j fastest
//!   weights  per level ℓ: side_ℓ² × k × s   W_v[x, j], texel (y·side + x), j fastest
//!   crc      u32               CRC-32 of the block from k to the end of the weights
//! end      8 bytes  "PDBTFEND"
//! ```
//! `s` is the scalar type of the header (f16 or f32). The header payload: `texels` u32,
//! `levels` u32, `lights` u32, `views` u32, `k_max` u32, `scalar` u32 (1 = f16,
//! 2 = f32), `patch_size_m` f64, `patch_center_m` 2 × f64, per light `id` u32 and
//! direction 3 × f64, per view the same, `paint` (u32 length + UTF-8).
//! Directions are unit vectors in the sample frame (z = normal) from the patch centre
//! to the flash (lights) or the camera's projection centre (views).

use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use half::f16;
use nalgebra::Vector3;

use super::interp::DirectionMesh;
use super::mip::level_side;
use super::pca::ViewPca;
use super::{BtfError, io_err};

/// The format version this build reads and writes.
pub const FORMAT_VERSION: u32 = 1;
/// First eight bytes of every `.btf` file.
pub const MAGIC: [u8; 8] = *b"PDBTF\r\n\x1a";
/// Last eight bytes.
pub const END: [u8; 8] = *b"PDBTFEND";

/// Storage type of the blocks.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Scalar {
    F16,
    F32,
}

impl Scalar {
    pub fn bytes(self) -> usize {
        match self {
            Scalar::F16 => 2,
            Scalar::F32 => 4,
        }
    }
    fn code(self) -> u32 {
        match self {
            Scalar::F16 => 1,
            Scalar::F32 => 2,
        }
    }
    pub fn parse(s: &str) -> Option<Scalar> {
        match s {
            "f16" => Some(Scalar::F16),
            "f32" => Some(Scalar::F32),
            _ => None,
        }
    }
}

/// Everything the file says before the view blocks.
#[derive(Clone, Debug, PartialEq)]
pub struct BtfHeader {
    /// Side of the patch at level 0, texels.
    pub texels: u32,
    /// MIP levels including level 0.
    pub levels: u32,
    /// Requested components (per-view counts may be lower).
    pub k_max: u32,
    pub scalar: Scalar,
    /// Side of the patch, metres.
    pub patch_size_m: f64,
    /// Centre of the patch on the sample plane, metres.
    pub patch_center_m: [f64; 2],
    /// Rig ids (flash = camera id) and unit directions of the lights.
    pub light_ids: Vec<u32>,
    pub light_directions: Vec<Vector3<f64>>,
    /// Rig ids and unit directions of the views.
    pub view_ids: Vec<u32>,
    pub view_directions: Vec<Vector3<f64>>,
    /// Name of the paint whose model was subtracted.
    pub paint: String,
}

impl BtfHeader {
    fn encode(&self) -> Vec<u8> {
        let mut b = Vec::new();
        for v in [
            self.texels,
            self.levels,
            self.light_ids.len() as u32,
            self.view_ids.len() as u32,
            self.k_max,
            self.scalar.code(),
        ] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        for v in [self.patch_size_m, self.patch_center_m[0], self.patch_center_m[1]] {
            b.extend_from_slice(&v.to_le_bytes());
        }
        for (ids, dirs) in [
            (&self.light_ids, &self.light_directions),
            (&self.view_ids, &self.view_directions),
        ] {
            for (id, d) in ids.iter().zip(dirs) {
                b.extend_from_slice(&id.to_le_bytes());
                for c in [d.x, d.y, d.z] {
                    b.extend_from_slice(&c.to_le_bytes());
                }
            }
        }
        b.extend_from_slice(&(self.paint.len() as u32).to_le_bytes());
        b.extend_from_slice(self.paint.as_bytes());
        b
    }

    fn decode(bytes: &[u8], path: &Path) -> Result<BtfHeader, BtfError> {
        let mut r = Reader::new(bytes, path, 16);
        let texels = r.u32("header")?;
        let levels = r.u32("header")?;
        let lights = r.u32("header")? as usize;
        let views = r.u32("header")? as usize;
        let k_max = r.u32("header")?;
        let scalar = match r.u32("header")? {
            1 => Scalar::F16,
            2 => Scalar::F32,
            other => return Err(format_err(path, format!("unknown scalar type {other}"))),
        };
        let patch_size_m = r.f64("header")?;
        let patch_center_m = [r.f64("header")?, r.f64("header")?];
        let mut dirs = |n: usize| -> Result<(Vec<u32>, Vec<Vector3<f64>>), BtfError> {
            let (mut ids, mut ds) = (Vec::new(), Vec::new());
            for _ in 0..n {
                ids.push(r.u32("header")?);
                ds.push(Vector3::new(r.f64("header")?, r.f64("header")?, r.f64("header")?));
            }
            Ok((ids, ds))
        };
        if lights.saturating_add(views) > bytes.len() / 28 {
            return Err(format_err(
                path,
                format!("header claims {lights} lights and {views} views"),
            ));
        }
        let (light_ids, light_directions) = dirs(lights)?;
        let (view_ids, view_directions) = dirs(views)?;
        let n = r.u32("header")? as usize;
        let paint = String::from_utf8(r.take(n, "header")?.to_vec())
            .map_err(|_| format_err(path, "paint name is not UTF-8".into()))?;
        let h = BtfHeader {
            texels,
            levels,
            k_max,
            scalar,
            patch_size_m,
            patch_center_m,
            light_ids,
            light_directions,
            view_ids,
            view_directions,
            paint,
        };
        h.check().map_err(|m| format_err(path, m))?;
        Ok(h)
    }

    /// Consistency of the header's fields.
    pub fn check(&self) -> Result<(), String> {
        if self.texels == 0 || self.texels > 1 << 14 {
            return Err(format!("texels = {} is out of range", self.texels));
        }
        if self.levels == 0 || level_side(self.texels, self.levels - 1) < 1 || self.levels > 15 {
            return Err(format!("levels = {} for {} texels", self.levels, self.texels));
        }
        if self.light_ids.is_empty() || self.view_ids.is_empty() {
            return Err("no lights or no views".into());
        }
        if !(self.patch_size_m > 0.0 && self.patch_size_m.is_finite()) {
            return Err(format!("patch size {} m", self.patch_size_m));
        }
        for d in self.light_directions.iter().chain(&self.view_directions) {
            if d.norm().is_nan() || (d.norm() - 1.0).abs() >= 1e-6 {
                return Err(format!("direction {d:?} is not a unit vector"));
            }
        }
        Ok(())
    }

    /// Number of values per view column: 3 · lights.
    pub fn columns(&self) -> usize {
        3 * self.light_ids.len()
    }

    /// Bytes of one view block with `k` components.
    pub fn view_block_bytes(&self, k: usize) -> u64 {
        let s = self.scalar.bytes() as u64;
        let n = self.columns() as u64;
        let texels: u64 = (0..self.levels)
            .map(|l| u64::from(level_side(self.texels, l)).pow(2))
            .sum();
        4 + 4 * k as u64 + s * (n + n * k as u64 + texels * k as u64) + 4
    }

    /// The uncompressed size of the level-0 BTF at `bytes` per value (texels² × lights
    /// × views × 3).
    pub fn raw_bytes(&self, bytes: u64) -> u64 {
        u64::from(self.texels).pow(2) * self.light_ids.len() as u64 * self.view_ids.len() as u64 * 3 * bytes
    }
}

fn format_err(path: &Path, message: String) -> BtfError {
    BtfError::Format {
        path: path.to_path_buf(),
        message,
    }
}

/// Bounds-checked little-endian reads that name the file on failure.
struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
    path: &'a Path,
    /// Offset of `bytes[0]` in the file.
    base: u64,
    file_len: u64,
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8], path: &'a Path, base: u64) -> Reader<'a> {
        Reader {
            bytes,
            pos: 0,
            path,
            base,
            file_len: base + bytes.len() as u64,
        }
    }
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], BtfError> {
        if self.bytes.len() - self.pos < n {
            return Err(BtfError::Truncated {
                path: self.path.to_path_buf(),
                what: what.to_string(),
                offset: self.base + self.pos as u64,
                needed: n as u64,
                len: self.file_len,
            });
        }
        let s = &self.bytes[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u32(&mut self, what: &str) -> Result<u32, BtfError> {
        Ok(u32::from_le_bytes(
            self.take(4, what)?.try_into().unwrap_or_default(),
        ))
    }
    fn f64(&mut self, what: &str) -> Result<f64, BtfError> {
        Ok(f64::from_le_bytes(
            self.take(8, what)?.try_into().unwrap_or_default(),
        ))
    }
}

fn push_scalars(out: &mut Vec<u8>, values: &[f32], scalar: Scalar) {
    match scalar {
        Scalar::F16 => values
            .iter()
            .for_each(|v| out.extend_from_slice(&f16::from_f32(*v).to_le_bytes())),
        Scalar::F32 => values
            .iter()
            .for_each(|v| out.extend_from_slice(&v.to_le_bytes())),
    }
}

fn read_scalars(bytes: &[u8], scalar: Scalar) -> Vec<f32> {
    match scalar {
        Scalar::F16 => bytes
            .chunks_exact(2)
            .map(|c| f16::from_le_bytes([c[0], c[1]]).to_f32())
            .collect(),
        Scalar::F32 => bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
    }
}

/// Writes a `.btf` file view by view: the views stream through, only one is in memory.
/// The file appears under its name only when [`BtfWriter::finish`] succeeds.
pub struct BtfWriter {
    header: BtfHeader,
    out: BufWriter<std::fs::File>,
    path: PathBuf,
    tmp: PathBuf,
    written: usize,
    bytes: u64,
}

impl BtfWriter {
    pub fn create(path: &Path, header: BtfHeader) -> Result<BtfWriter, BtfError> {
        header.check().map_err(|m| format_err(path, m))?;
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        }
        let mut name = path.file_name().map(|n| n.to_os_string()).unwrap_or_default();
        name.push(".partial");
        let tmp = path.with_file_name(name);
        let file = std::fs::File::create(&tmp).map_err(io_err(&tmp))?;
        let mut out = BufWriter::with_capacity(1 << 20, file);
        let payload = header.encode();
        let mut head = Vec::with_capacity(payload.len() + 20);
        head.extend_from_slice(&MAGIC);
        head.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        head.extend_from_slice(&(payload.len() as u32).to_le_bytes());
        head.extend_from_slice(&payload);
        head.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
        out.write_all(&head).map_err(io_err(&tmp))?;
        Ok(BtfWriter {
            header,
            out,
            path: path.to_path_buf(),
            tmp,
            written: 0,
            bytes: head.len() as u64,
        })
    }

    /// Appends the next view: its factorisation and the weights of every level
    /// (level 0 first, as [`super::mip::pyramid`] returns them).
    pub fn write_view(&mut self, pca: &ViewPca, level_weights: &[Vec<f32>]) -> Result<(), BtfError> {
        let h = &self.header;
        let view = self.written;
        if view >= h.view_ids.len() {
            return Err(format_err(
                &self.path,
                format!("more views than the header's {}", h.view_ids.len()),
            ));
        }
        let k = pca.k;
        let bad = |m: String| {
            format_err(
                &self.path,
                format!("view {} (camera {}): {m}", view, h.view_ids[view]),
            )
        };
        if pca.mean.len() != h.columns() || pca.components.len() != h.columns() * k {
            return Err(bad(format!(
                "{} mean values for {} columns",
                pca.mean.len(),
                h.columns()
            )));
        }
        if level_weights.len() != h.levels as usize {
            return Err(bad(format!(
                "{} levels, the header says {}",
                level_weights.len(),
                h.levels
            )));
        }
        for (l, w) in level_weights.iter().enumerate() {
            let side = level_side(h.texels, l as u32) as usize;
            if w.len() != side * side * k {
                return Err(bad(format!(
                    "level {l}: {} weights for {side}² texels × {k}",
                    w.len()
                )));
            }
        }
        let mut block = Vec::with_capacity(h.view_block_bytes(k) as usize);
        block.extend_from_slice(&(k as u32).to_le_bytes());
        for e in &pca.eigenvalues {
            block.extend_from_slice(&(*e as f32).to_le_bytes());
        }
        push_scalars(&mut block, &pca.mean, h.scalar);
        push_scalars(&mut block, &pca.components, h.scalar);
        for w in level_weights {
            push_scalars(&mut block, w, h.scalar);
        }
        let crc = crc32fast::hash(&block);
        block.extend_from_slice(&crc.to_le_bytes());
        self.out.write_all(&block).map_err(io_err(&self.tmp))?;
        self.bytes += block.len() as u64;
        self.written += 1;
        Ok(())
    }

    /// Writes the end marker, syncs and renames the file into place; returns its size.
    pub fn finish(mut self) -> Result<u64, BtfError> {
        if self.written != self.header.view_ids.len() {
            return Err(format_err(
                &self.path,
                format!(
                    "{} views written, the header has {}",
                    self.written,
                    self.header.view_ids.len()
                ),
            ));
        }
        self.out.write_all(&END).map_err(io_err(&self.tmp))?;
        let file = self
            .out
            .into_inner()
            .map_err(|e| io_err(&self.tmp)(e.into_error()))?;
        file.sync_all().map_err(io_err(&self.tmp))?;
        drop(file);
        std::fs::rename(&self.tmp, &self.path).map_err(io_err(&self.path))?;
        if let Some(dir) = self.path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::File::open(dir)
                .and_then(|d| d.sync_all())
                .map_err(io_err(dir))?;
        }
        Ok(self.bytes + END.len() as u64)
    }
}

/// One view of a file, expanded to f32.
#[derive(Clone, Debug)]
pub struct ViewBlock {
    pub k: usize,
    pub eigenvalues: Vec<f32>,
    pub mean: Vec<f32>,
    pub components: Vec<f32>,
    /// Per level, texel-major, k fastest.
    pub weights: Vec<Vec<f32>>,
}

/// A compressed flake BTF, read and verified.
#[derive(Clone, Debug)]
pub struct BtfFile {
    pub header: BtfHeader,
    pub views: Vec<ViewBlock>,
    /// Size on disk.
    pub file_bytes: u64,
    light_mesh: DirectionMesh,
    view_mesh: DirectionMesh,
}

impl BtfFile {
    /// Reads a `.btf` file, checking the magic, version, every checksum and the length.
    pub fn open(path: &Path) -> Result<BtfFile, BtfError> {
        let bytes = std::fs::read(path).map_err(io_err(path))?;
        let mut r = Reader::new(&bytes, path, 0);
        if r.take(8, "magic")
            .map_err(|_| BtfError::Magic { path: path.into() })?
            != MAGIC
        {
            return Err(BtfError::Magic { path: path.into() });
        }
        let version = r.u32("version")?;
        if version != FORMAT_VERSION {
            return Err(BtfError::Version {
                path: path.into(),
                found: version,
                supported: FORMAT_VERSION,
            });
        }
        let hlen = r.u32("header length")? as usize;
        let payload = r.take(hlen, "header")?;
        let stored = r.u32("header checksum")?;
        let computed = crc32fast::hash(payload);
        if stored != computed {
            return Err(BtfError::Checksum {
                path: path.into(),
                what: "header".into(),
                stored,
                computed,
            });
        }
        let header = BtfHeader::decode(payload, path)?;
        let n = header.columns();
        let s = header.scalar.bytes();
        let mut views = Vec::with_capacity(header.view_ids.len());
        for (v, id) in header.view_ids.iter().enumerate() {
            let what = format!("view {v} (camera {id})");
            let start = r.pos;
            let k = r.u32(&what)? as usize;
            if k == 0 || k > n {
                // A wrong count would misread everything after it: check the block first.
                return Err(format_err(
                    path,
                    format!("{what}: k = {k} with {n} columns (corrupt)"),
                ));
            }
            let eigen = r.take(4 * k, &what)?;
            let mean = r.take(s * n, &what)?;
            let comps = r.take(s * n * k, &what)?;
            let mut weights = Vec::with_capacity(header.levels as usize);
            for l in 0..header.levels {
                let side = level_side(header.texels, l) as usize;
                weights.push(r.take(s * side * side * k, &what)?);
            }
            let end = r.pos;
            let stored = r.u32(&what)?;
            let computed = crc32fast::hash(&bytes[start..end]);
            if stored != computed {
                return Err(BtfError::Checksum {
                    path: path.into(),
                    what,
                    stored,
                    computed,
                });
            }
            views.push(ViewBlock {
                k,
                eigenvalues: read_scalars(eigen, Scalar::F32),
                mean: read_scalars(mean, header.scalar),
                components: read_scalars(comps, header.scalar),
                weights: weights.iter().map(|w| read_scalars(w, header.scalar)).collect(),
            });
        }
        if r.take(8, "end marker")? != END {
            return Err(format_err(
                path,
                "no end marker after the last view (corrupt)".into(),
            ));
        }
        if r.pos != bytes.len() {
            return Err(format_err(
                path,
                format!("{} bytes after the end marker", bytes.len() - r.pos),
            ));
        }
        let light_mesh = DirectionMesh::new(&header.light_directions);
        let view_mesh = DirectionMesh::new(&header.view_directions);
        Ok(BtfFile {
            header,
            views,
            file_bytes: bytes.len() as u64,
            light_mesh,
            view_mesh,
        })
    }

    /// Side of the patch at level 0, e.g. 128.
    pub fn texels(&self) -> u32 {
        self.header.texels
    }

    /// Number of MIP levels including level 0.
    pub fn levels(&self) -> u32 {
        self.header.levels
    }

    /// Side of the patch in metres, e.g. 0.012.
    pub fn patch_size_m(&self) -> f64 {
        self.header.patch_size_m
    }

    /// `BTF̄` at a texel of a level for the rig's light and view with these indices
    /// (indices into the header's lists): `Σ_k W_v[x,k]·C_v[(c,l),k] + M_v[(c,l)]`.
    /// Texel coordinates wrap (the patch tiles), the level is clamped to the last, and
    /// out-of-range light or view indices give zero.
    pub fn eval(&self, texel: [u32; 2], level: u32, light: usize, view: usize) -> [f32; 3] {
        let (Some(vb), true) = (self.views.get(view), light < self.header.light_ids.len()) else {
            return [0.0; 3];
        };
        let level = level.min(self.header.levels - 1);
        let side = level_side(self.header.texels, level);
        let t = ((texel[1] % side) * side + texel[0] % side) as usize;
        let k = vb.k;
        let w = &vb.weights[level as usize][t * k..(t + 1) * k];
        let mut rgb = [0f32; 3];
        for (c, out) in rgb.iter_mut().enumerate() {
            let col = 3 * light + c;
            let comp = &vb.components[col * k..(col + 1) * k];
            *out = w.iter().zip(comp).map(|(a, b)| a * b).sum::<f32>() + vb.mean[col];
        }
        rgb
    }

    /// Interpolated between the sampled directions (barycentric on the hemisphere
    /// triangulation of the rig directions, [`DirectionMesh`]), unit vectors in the
    /// sample frame (z = normal).
    pub fn eval_directions(
        &self,
        texel: [u32; 2],
        level: u32,
        omega_i: &Vector3<f64>,
        omega_o: &Vector3<f64>,
    ) -> [f32; 3] {
        let li = self.light_mesh.weights(omega_i);
        let vi = self.view_mesh.weights(omega_o);
        let mut rgb = [0f32; 3];
        for (v, wv) in vi {
            for (l, wl) in li {
                let w = (wv * wl) as f32;
                if w == 0.0 {
                    continue;
                }
                let e = self.eval(texel, level, l, v);
                for c in 0..3 {
                    rgb[c] += w * e[c];
                }
            }
        }
        rgb
    }

    /// A multi-line description: header, sizes, components per view.
    pub fn describe(&self) -> String {
        let h = &self.header;
        let ks: Vec<usize> = self.views.iter().map(|v| v.k).collect();
        let k_min = ks.iter().min().copied().unwrap_or(0);
        let k_max = ks.iter().max().copied().unwrap_or(0);
        let mut s = String::new();
        s += &format!("format version {FORMAT_VERSION}, paint \"{}\"\n", h.paint);
        s += &format!(
            "patch {} × {} texels over {:.2} mm × {:.2} mm at ({:.2}, {:.2}) mm, {} MIP levels\n",
            h.texels,
            h.texels,
            h.patch_size_m * 1e3,
            h.patch_size_m * 1e3,
            h.patch_center_m[0] * 1e3,
            h.patch_center_m[1] * 1e3,
            h.levels
        );
        s += &format!(
            "{} lights × {} views, {:?} blocks, k ≤ {} (per view {k_min}..{k_max})\n",
            h.light_ids.len(),
            h.view_ids.len(),
            h.scalar,
            h.k_max
        );
        s += &format!(
            "size {:.2} MB; raw level 0 {:.2} MB as f16, {:.2} MB as f32\n",
            self.file_bytes as f64 / 1e6,
            h.raw_bytes(2) as f64 / 1e6,
            h.raw_bytes(4) as f64 / 1e6
        );
        s
    }
}
