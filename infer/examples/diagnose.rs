use mp_infer::pair_set::read_pair_set;
use mp_infer::registration::evaluate::{evaluate, truncated_chamfer};
use mp_infer::registration::icp::{IcpConfig, icp_level};
use mp_infer::registration::{PreparedCloud, RegistrationConfig, register};
use mp_library::Pose;

fn main() {
    let dir = std::env::args().nth(1).unwrap();
    let only = std::env::args().nth(2).unwrap_or_default();
    let cfg = RegistrationConfig::default();
    for p in read_pair_set(std::path::Path::new(&dir)).unwrap() {
        if !p.object.contains(&only) && !p.id.contains(&only) {
            continue;
        }
        let (mut s, mut t) = p.load().unwrap();
        s.colors = None;
        t.colors = None;
        let r = register(&s, &t, &cfg, 0).unwrap();
        let sp = PreparedCloud::new(&s, 0.004, &cfg.normals, None, "s").unwrap();
        let tp = PreparedCloud::new(&t, 0.004, &cfg.normals, None, "t").unwrap();
        let icp = IcpConfig {
            use_color: false,
            ..cfg.icp.clone()
        };
        let mut pose: Pose = *p.truth();
        for k in 0..3 {
            let (sl, tl) = (sp.level(k.min(1)), tp.level(k));
            let d = icp.max_correspondence_distance[k];
            pose = icp_level(
                &sl.as_source(),
                &tl.as_target(d),
                &pose,
                d,
                icp.max_iterations[k],
                &icp,
            )
            .0;
        }
        let (sj, tj) = (sp.level(1), tp.level(1));
        let cost = |q: &Pose| {
            truncated_chamfer(
                sj.points(),
                &sj.tree,
                tj.points(),
                &tj.tree,
                q,
                cfg.score_cap,
                cfg.score_cap_target,
            )
        };
        let fit = |q: &Pose| evaluate(sj.points(), &tp.level(2).tree, q, 0.006).fitness;
        let c = s.centroid();
        let e = |q: &Pose| p.error(q, &c);
        let (er, et) = e(&r.transform);
        let (gr, gt) = e(&pose);
        for cap in [0.006, 0.01, 0.02, 0.04] {
            let f = |q: &Pose| {
                (
                    truncated_chamfer(sj.points(), &sj.tree, &[], &tj.tree, q, cap, cap),
                    truncated_chamfer(&[], &sj.tree, tj.points(), &tj.tree, q, cap, cap),
                )
            };
            let (a, b) = (f(&r.transform), f(&pose));
            println!(
                "   cap {cap}: chosen fwd {:.3} bwd {:.3} | truth fwd {:.3} bwd {:.3}",
                a.0 * 2e3 - cap * 1e3,
                a.1 * 2e3 - cap * 1e3,
                b.0 * 2e3 - cap * 1e3,
                b.1 * 2e3 - cap * 1e3
            );
        }
        println!("   delta {}", axis(&(p.truth().inverse() * r.transform)));
        println!(
            "{} {:14} chosen {:7.2}° {:5.1}mm cost {:.3}mm fit {:.3} | truth-refined {:5.2}° {:4.1}mm cost {:.3}mm fit {:.3} raw-truth cost {:.3} {}",
            p.id,
            p.object,
            er,
            et * 1e3,
            cost(&r.transform) * 1e3,
            fit(&r.transform),
            gr,
            gt * 1e3,
            cost(&pose) * 1e3,
            fit(&pose),
            cost(p.truth()) * 1e3,
            r.strategy
        );
    }
}
#[allow(dead_code)]
fn axis(p: &Pose) -> String {
    let (ax, ang) = p
        .rotation
        .axis_angle()
        .map(|(a, g)| (a.into_inner(), g))
        .unwrap_or((nalgebra::Vector3::z(), 0.0));
    format!(
        "axis ({:.2},{:.2},{:.2}) {:.1}°",
        ax.x,
        ax.y,
        ax.z,
        ang.to_degrees()
    )
}
