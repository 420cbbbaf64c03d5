//! Shaping data for drawing: bounded point counts and rolling means.

/// Averages consecutive buckets so at most `max` points remain (the first and last buckets
/// keep the ends of the curve); non-finite points are dropped first.
pub fn downsample(points: &[(f64, f64)], max: usize) -> Vec<(f64, f64)> {
    let finite: Vec<(f64, f64)> = points
        .iter()
        .copied()
        .filter(|(x, y)| x.is_finite() && y.is_finite())
        .collect();
    if max == 0 || finite.len() <= max {
        return finite;
    }
    let n = finite.len();
    (0..max)
        .filter_map(|b| {
            let lo = b * n / max;
            let hi = ((b + 1) * n / max).max(lo + 1).min(n);
            let bucket = finite.get(lo..hi)?;
            let k = bucket.len() as f64;
            let (sx, sy) = bucket
                .iter()
                .fold((0.0, 0.0), |(sx, sy), (x, y)| (sx + x, sy + y));
            Some((sx / k, sy / k))
        })
        .collect()
}

/// Rolling mean of `values` over the last `window` entries, paired with `xs`.
pub fn rolling_mean(xs: &[f64], values: &[f64], window: usize) -> Vec<(f64, f64)> {
    let window = window.max(1);
    let mut out = Vec::with_capacity(values.len());
    let mut sum = 0.0;
    for (i, (x, v)) in xs.iter().zip(values).enumerate() {
        sum += v;
        if i >= window {
            if let Some(old) = values.get(i - window) {
                sum -= old;
            }
        }
        let k = (i + 1).min(window) as f64;
        out.push((*x, sum / k));
    }
    out
}
