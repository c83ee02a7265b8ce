//! Reflectance formulas shared by the simulator, the fit and the renderer.
