//! The fixed 2-D sin-cos table of GR-1's video decoder (`decoder_pos_embed`).
//!
//! bytedance/GR-1@4a2e956:models/transformer_utils.py `get_2d_sincos_pos_embed(D, grid)`: for
//! patch `n` at row `i = n / grid`, column `j = n % grid`, `pe[n] = concat(E(j), E(i))` — the
//! first half encodes the **column**, because `np.meshgrid(grid_w, grid_h)` puts w first. The
//! 1-D `E(p)` of width `D/2` is `concat(sin(p * w_k), cos(p * w_k))` with
//! `w_k = 10000^(-k / (D/4))`, `k = 0..D/4`. Computed in f64, returned as f32.

use candle_core::{Device, Result, Tensor};

/// `(1, grid * grid, dim)` table; `dim` must be a multiple of 4.
pub fn sincos_2d(dim: usize, grid: usize, dev: &Device) -> Result<Tensor> {
    if !dim.is_multiple_of(4) {
        candle_core::bail!("sin-cos table width {dim} is not a multiple of 4")
    }
    let quarter = dim / 4;
    let omega: Vec<f64> = (0..quarter)
        .map(|k| 1.0 / 10000f64.powf(k as f64 / quarter as f64))
        .collect();
    let mut table = Vec::with_capacity(grid * grid * dim);
    for n in 0..grid * grid {
        let (row, col) = ((n / grid) as f64, (n % grid) as f64);
        for pos in [col, row] {
            table.extend(omega.iter().map(|w| (pos * w).sin() as f32));
            table.extend(omega.iter().map(|w| (pos * w).cos() as f32));
        }
    }
    Tensor::from_vec(table, (1, grid * grid, dim), dev)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_half_encodes_the_column() -> Result<()> {
        let t = sincos_2d(8, 3, &Device::Cpu)?
            .squeeze(0)?
            .to_vec2::<f32>()?;
        // patch 1 = row 0, column 1: column half is sin(1), sin(0.01), cos(1), cos(0.01).
        let want = [
            1f64.sin(),
            0.01f64.sin(),
            1f64.cos(),
            0.01f64.cos(),
            0.,
            0.,
            1.,
            1.,
        ];
        for (g, w) in t[1].iter().zip(want) {
            assert!((*g as f64 - w).abs() < 1e-6, "{g} vs {w}");
        }
        // patch 3 = row 1, column 0: the row half moves.
        assert!((t[3][4] as f64 - 1f64.sin()).abs() < 1e-6);
        assert_eq!(t[3][0], 0.0);
        Ok(())
    }
}
