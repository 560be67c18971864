//! The engine on another simulator's registration pairs
//! (`../shared/pairs-dev`, read in place, never copied into the
//! repository), scored symmetry-aware as `score_pairs.py` scores them.
//! Skips, saying so, where the folder is absent (a user's clone).

use std::path::PathBuf;

use mp_infer::pair_set::read_pair_set;
use mp_infer::registration::{RegistrationConfig, register};
use rayon::prelude::*;

fn pairs_dev() -> Option<PathBuf> {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/pairs-dev");
    if dir.join("pairs.json").is_file() {
        Some(dir)
    } else {
        eprintln!(
            "skipped: {} is absent (the shared development pairs)",
            dir.display()
        );
        None
    }
}

#[test]
fn foreign_pairs_register_symmetry_aware_and_the_mug_keeps_its_handle() {
    let Some(dir) = pairs_dev() else { return };
    let pairs = read_pair_set(&dir).expect("pairs-dev reads");
    assert_eq!(pairs.len(), 80);
    let cfg = RegistrationConfig::default();
    // Pairs in parallel, each registration on one thread: the result does
    // not depend on the thread count.
    let errors: Vec<(String, f64, f64)> = pairs
        .par_iter()
        .map(|p| {
            let (s, t) = p.load().expect("pair reads");
            let r = register(&s, &t, &cfg, 0).expect("valid clouds");
            let (deg, m) = p.error(&r.transform, &s.centroid());
            (p.object.clone(), deg, m)
        })
        .collect();
    let within =
        |rows: &[&(String, f64, f64)], d: f64, m: f64| rows.iter().filter(|r| r.1 < d && r.2 < m).count();
    let all: Vec<_> = errors.iter().collect();
    let mugs: Vec<_> = errors.iter().filter(|r| r.0.ends_with("/mug")).collect();
    let (ok5, ok2, mug5) = (
        within(&all, 5.0, 0.005),
        within(&all, 2.0, 0.002),
        within(&mugs, 5.0, 0.005),
    );
    println!(
        "pairs-dev: {ok5}/80 at 5°/5 mm, {ok2}/80 at 2°/2 mm; mug {mug5}/{}",
        mugs.len()
    );
    // main before this engine: 61/80, 26/80, mug 1/8; with the robust
    // symmetric refinement: 78/80, 66/80, mug 6/8.
    assert!(ok5 >= 76, "{ok5}/80 at 5°/5 mm");
    assert!(ok2 >= 62, "{ok2}/80 at 2°/2 mm");
    assert!(mug5 >= 5, "mug {mug5}/{} at 5°/5 mm", mugs.len());
}
