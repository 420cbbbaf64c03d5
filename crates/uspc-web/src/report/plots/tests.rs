use super::*;

#[test]
fn interp_and_band_on_a_common_grid() {
    let a = vec![(0.0, 0.0), (10.0, 10.0)];
    let b = vec![(0.0, 2.0), (10.0, 12.0)];
    assert_eq!(interp(&a, 5.0), Some(5.0));
    assert_eq!(interp(&a, 11.0), None);
    let bd = band(&[a, b]);
    assert_eq!(bd.len(), GRID);
    let (x, m, s) = bd[0];
    assert_eq!((x, m), (0.0, 1.0));
    assert!((s - 2f64.sqrt()).abs() < 1e-12);
    assert!(band(&[vec![]]).is_empty());
    // Only where every seed has data: here steps 5 to 10.
    let c = vec![(5.0, 1.0), (20.0, 1.0)];
    let bd = band(&[vec![(0.0, 0.0), (10.0, 0.0)], c]);
    assert_eq!((bd[0].0, bd[bd.len() - 1].0), (5.0, 10.0));
    assert!(
        band(&[vec![(0.0, 0.0)], vec![(1.0, 1.0)]]).is_empty(),
        "no overlap"
    );
}

#[test]
fn ids_are_slugs() {
    assert_eq!(slug("ucb-td3lag/L 0"), "ucb-td3lag_L_0");
}
