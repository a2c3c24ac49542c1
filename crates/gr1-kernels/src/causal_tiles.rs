//! Where a causal `keep` mask lets attention stop early: GPT-2's scores past the diagonal are
//! replaced by -1e4 (`S * keep + bias`, keep 0 and the bias -1e4 there), so their probabilities
//! are exactly 0 in f32 and every product that reads them adds nothing. The packed-head path of
//! [`crate::attention`] computes each tile of [`TILE`] query rows only up to the keys its rows
//! can see ([`CausalTiles::widths`]), which halves the trunk's attention work, and checks per
//! row that what it skips really is 0: a skipped score (the bias alone, as keep is 0) at least
//! 87.34 below the row's maximum has an exponential of exactly 0 (see
//! [`crate::head_products::EXP_ZERO_BELOW`]). A row that fails the check (a bias that does not
//! mask, as in a plain keep mask) takes its tile's whole width, so the results are those of the
//! full computation in every case.

/// Query rows per tile, and keys per key tile: one 16-lane vector.
pub(crate) const TILE: usize = 16;

/// The tiles of one attention's `(nq, nk)` keep mask.
pub(crate) struct CausalTiles {
    /// Per tile of [`TILE`] query rows: the lanes (a multiple of 16, at most `nk` rounded up to
    /// 16) past which `keep` is 0 in all of its rows.
    widths: Vec<usize>,
    /// Per batch element (when the bias has one block each, else one) and query row: the
    /// largest score past its tile's width, which is the bias there (0 without a bias); minus
    /// infinity where nothing lies past it.
    beyond: Vec<f32>,
    per_batch: bool,
    nq: usize,
}

impl CausalTiles {
    /// The tiles of `keep` `(nq, nk)` with `bias` (one `(nq, nk)` block, or one per batch
    /// element of `b`), or None when no tile ends before the last key.
    pub(crate) fn new(
        keep: &[f32],
        bias: Option<(&[f32], bool)>,
        (b, nq, nk): (usize, usize, usize),
    ) -> Option<Self> {
        let nkp = nk.div_ceil(16) * 16;
        if nk == 0 || nq == 0 || keep.len() < nq * nk {
            return None;
        }
        let widths: Vec<usize> = (0..nq.div_ceil(TILE))
            .map(|i| {
                let reach = (i * TILE..((i + 1) * TILE).min(nq))
                    .map(|r| {
                        keep[r * nk..(r + 1) * nk]
                            .iter()
                            .rposition(|&k| k != 0.0)
                            .map_or(0, |t| t + 1)
                    })
                    .max()
                    .unwrap_or(0);
                (reach.div_ceil(16) * 16).clamp(16, nkp)
            })
            .collect();
        if widths.iter().all(|&w| w == nkp) {
            return None;
        }
        let per_batch = matches!(bias, Some((_, true)));
        let blocks = if per_batch { b } else { 1 };
        let mut beyond = vec![f32::NEG_INFINITY; blocks * nq];
        for (bi, row_beyond) in beyond.chunks_exact_mut(nq).enumerate() {
            for (r, out) in row_beyond.iter_mut().enumerate() {
                let w = widths[r / TILE].min(nk);
                if w == nk {
                    continue;
                }
                *out = match bias {
                    Some((data, per)) => {
                        let base = if per { bi * nq * nk } else { 0 } + r * nk;
                        data[base + w..base + nk]
                            .iter()
                            .fold(f32::NEG_INFINITY, |m, &v| m.max(v))
                    }
                    None => 0.0,
                };
            }
        }
        Some(Self {
            widths,
            beyond,
            per_batch,
            nq,
        })
    }

    /// Tile `i`'s width.
    pub(crate) fn width(&self, i: usize) -> usize {
        self.widths[i]
    }

    /// Whether what row `r` of batch element `bi` skips past its tile's width has probability
    /// exactly 0, given the maximum `max` of the scores it computed.
    pub(crate) fn skips_only_zeros(&self, bi: usize, r: usize, max: f32) -> bool {
        let block = if self.per_batch { bi } else { 0 };
        self.beyond[block * self.nq + r] - max < crate::head_products::EXP_ZERO_BELOW
    }
}

/// Row `r`'s computed width, given the tiles' widths (all `nk` when `widths` is empty).
pub(crate) fn row_width(widths: &[usize], r: usize, nk: usize) -> usize {
    widths.get(r / TILE).map_or(nk, |&w| w.min(nk))
}

/// The first query row that reaches into key tile `j` (keys `j * TILE..`): the rows before it
/// have probability 0 on those keys, so the products over the query rows for these keys (the
/// gradients of k and v) start there. `nq` when none does.
pub(crate) fn first_row_reaching(widths: &[usize], j: usize, nq: usize) -> usize {
    widths
        .iter()
        .position(|&w| w > j * TILE)
        .map_or(nq, |i| (i * TILE).min(nq))
}

/// Zeroes each row of `buf` (rows of `stride`) from its tile's width up to the largest width of
/// the tiles at and before it: the products over query rows read those lanes (a row past its
/// own width in a key tile an earlier row reaches), and they must read 0 there.
pub(crate) fn zero_to_reach(buf: &mut [f32], stride: usize, widths: &[usize]) {
    let mut reach = 0;
    for (i, &w) in widths.iter().enumerate() {
        reach = reach.max(w);
        if w < reach {
            for row in buf[i * TILE * stride..].chunks_exact_mut(stride).take(TILE) {
                row[w..reach].fill(0.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn causal(n: usize) -> Vec<f32> {
        (0..n * n).map(|i| (i % n <= i / n) as u8 as f32).collect()
    }

    #[test]
    fn causal_widths_follow_the_diagonal() {
        let n = 40;
        let bias: Vec<f32> = causal(n).iter().map(|k| (1.0 - k) * -1e4).collect();
        let t = CausalTiles::new(&causal(n), Some((&bias, false)), (1, n, n)).unwrap();
        assert_eq!(t.widths, vec![16, 32, 48]);
        // Row 3 skips keys 16..40, all at -1e4; the last tile skips nothing.
        assert_eq!(t.beyond[3], -1e4);
        assert_eq!(t.beyond[35], f32::NEG_INFINITY);
        assert!(t.skips_only_zeros(0, 3, 0.5));
        assert!(!t.skips_only_zeros(0, 3, -9950.0));
        assert_eq!(first_row_reaching(&t.widths, 0, n), 0);
        assert_eq!(first_row_reaching(&t.widths, 1, n), 16);
        assert_eq!(first_row_reaching(&t.widths, 2, n), 32);
        assert_eq!(first_row_reaching(&t.widths, 3, n), n);
        assert_eq!(row_width(&t.widths, 39, n), 40);
        assert_eq!(row_width(&[], 39, n), 40);
    }

    #[test]
    fn a_full_keep_has_no_tiles_and_a_small_bias_does_not_mask() {
        let n = 20;
        assert!(CausalTiles::new(&vec![1.0; n * n], None, (1, n, n)).is_none());
        let t = CausalTiles::new(&causal(n), None, (1, n, n)).unwrap();
        // Without a bias the skipped scores are 0, not masked: the check fails.
        assert!(!t.skips_only_zeros(0, 0, 1.0));
    }

    #[test]
    fn zeroes_up_to_the_reach_of_earlier_tiles() {
        let stride = 48;
        let mut buf = vec![7.0; 3 * TILE * stride];
        zero_to_reach(&mut buf, stride, &[32, 16, 48]);
        assert!(buf[..TILE * stride].iter().all(|&v| v == 7.0));
        let row = &buf[TILE * stride..TILE * stride + stride];
        assert!(row[..16].iter().all(|&v| v == 7.0));
        assert!(row[16..32].iter().all(|&v| v == 0.0));
        assert!(row[32..].iter().all(|&v| v == 7.0));
    }
}
