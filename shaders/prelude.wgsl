// Structs shared by several kernels. WGSL has no #include, so this file is
// prepended to every shader module when it is built (src/gpu/kernels.rs);
// each struct's Rust mirror is in src/gpu/params.rs, and
// tests/gpu_shaders.rs checks both layouts agree.

// One sampling step (matmul.wgsl's embed and ddim, fusion.wgsl); bound at a
// dynamic offset, so all steps live in one buffer written once per call.
struct Step {
    target_level: u32,
    z_off: u32,
    _pad0: u32,
    _pad1: u32,
    sqrt_a: f32,
    sqrt_1ma: f32,
    c_x0: f32,
    c_eps: f32,
    sigma: f32,
    _pad2: f32,
    _pad3: f32,
    _pad4: f32,
}

// The corruption jobs of an anomaly chunk, one block bound by noise.wgsl
// and kl.wgsl.
struct JobParams {
    windows: u32,
    steps: u32,
    dx: u32,
    m: u32,
    batch: u32,
    // 0 sweep, 1 global, 2 isolated sweep.
    mode: u32,
    // Jobs before this chunk; written before each chunk is submitted.
    job0: u32,
    jobs: u32,
    // 0 epsilon, 1 v_prediction, 2 sample.
    prediction: u32,
    n_levels: u32,
    // K, the level the isolated sweep hides the scored entry's step at.
    top: u32,
    _pad1: u32,
}

// One scored level (noise.wgsl, kl.wgsl).
struct Level {
    level: u32,
    // β(i)² / (2 β̃_i α(i) (1 − ᾱ(i))) over (|I| · samples), for kl.wgsl.
    weight: f32,
}
