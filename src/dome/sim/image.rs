//! Linear radiance images: what reaches a sensor, before response, noise and quantisation.

/// A linear RGB image in row-major order, radiance in the simulator's units
/// (W·sr⁻¹·m⁻² per channel, scaled by the flash's energy unit).
#[derive(Clone, Debug, PartialEq)]
pub struct LinearImage {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<[f32; 3]>,
}

impl LinearImage {
    pub fn new(width: u32, height: u32) -> LinearImage {
        LinearImage {
            width,
            height,
            pixels: vec![[0.0; 3]; width as usize * height as usize],
        }
    }

    pub fn get(&self, x: u32, y: u32) -> [f32; 3] {
        self.pixels[y as usize * self.width as usize + x as usize]
    }

    pub fn get_mut(&mut self, x: u32, y: u32) -> &mut [f32; 3] {
        &mut self.pixels[y as usize * self.width as usize + x as usize]
    }

    /// Rows as mutable slices, for parallel rendering.
    pub fn rows_mut(&mut self) -> std::slice::ChunksMut<'_, [f32; 3]> {
        self.pixels.chunks_mut(self.width as usize)
    }
}
