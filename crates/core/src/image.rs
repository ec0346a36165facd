//! Camera frames as plain RGB8 bytes: what the data pipeline, the evaluators and the server share
//! before anything becomes a tensor.

/// Bilinear resize of RGB8 to `size × size` (align_corners = false, as torch's interpolate).
pub fn resize_rgb(w: u32, h: u32, rgb: &[u8], size: usize) -> Vec<u8> {
    if w as usize == size && h as usize == size {
        return rgb.to_vec();
    }
    let (w, h) = (w as usize, h as usize);
    let mut out = vec![0u8; size * size * 3];
    let (sx, sy) = (w as f64 / size as f64, h as f64 / size as f64);
    for y in 0..size {
        let fy = ((y as f64 + 0.5) * sy - 0.5).clamp(0.0, (h - 1) as f64);
        let (y0, ty) = (fy.floor() as usize, fy - fy.floor());
        let y1 = (y0 + 1).min(h - 1);
        for x in 0..size {
            let fx = ((x as f64 + 0.5) * sx - 0.5).clamp(0.0, (w - 1) as f64);
            let (x0, tx) = (fx.floor() as usize, fx - fx.floor());
            let x1 = (x0 + 1).min(w - 1);
            for c in 0..3 {
                let p = |xx: usize, yy: usize| rgb[(yy * w + xx) * 3 + c] as f64;
                let v = p(x0, y0) * (1.0 - tx) * (1.0 - ty)
                    + p(x1, y0) * tx * (1.0 - ty)
                    + p(x0, y1) * (1.0 - tx) * ty
                    + p(x1, y1) * tx * ty;
                out[(y * size + x) * 3 + c] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}
