//! Monotone fits: a stem's diameter cannot grow with height, so a stem curve is fitted by
//! weighted isotonic regression (pool-adjacent-violators), non-increasing in height.

/// Weighted least-squares non-increasing fit of `y` over points already sorted by height.
/// Weights must be positive; an empty input gives an empty fit.
pub(crate) fn non_increasing(y: &[f64], w: &[f64]) -> Vec<f64> {
    // Blocks of pooled points: (mean, weight, count), merged while a block rises above the
    // one before it.
    let mut blocks: Vec<(f64, f64, usize)> = Vec::with_capacity(y.len());
    for (&v, &wt) in y.iter().zip(w) {
        blocks.push((v, wt, 1));
        while blocks.len() > 1 {
            let (m2, w2, n2) = blocks[blocks.len() - 1];
            let (m1, w1, n1) = blocks[blocks.len() - 2];
            if m2 <= m1 {
                break;
            }
            blocks.pop();
            let last = blocks.len() - 1;
            blocks[last] = ((m1 * w1 + m2 * w2) / (w1 + w2), w1 + w2, n1 + n2);
        }
    }
    blocks
        .iter()
        .flat_map(|&(m, _, n)| std::iter::repeat_n(m, n))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bump_is_pooled_and_a_falling_series_kept() {
        let fit = non_increasing(&[5.0, 4.0, 4.6, 3.0], &[1.0; 4]);
        assert_eq!(fit, vec![5.0, 4.3, 4.3, 3.0]);
        assert_eq!(
            non_increasing(&[3.0, 2.0, 1.0], &[1.0; 3]),
            vec![3.0, 2.0, 1.0]
        );
        // A heavy point pulls its pool toward itself.
        let fit = non_increasing(&[1.0, 2.0], &[3.0, 1.0]);
        assert!((fit[0] - 1.25).abs() < 1e-12 && (fit[1] - 1.25).abs() < 1e-12);
    }
}
