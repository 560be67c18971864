//! The task set, modelled on the Match Policy paper's RLBench tasks: what
//! the objects look like, where the expert grasps them, where they go, and
//! how precise "there" must be.

use mp_library::Pose;
use nalgebra::{Translation3, UnitQuaternion, Vector3};

use crate::Mesh;

/// How an object may be turned and still be right (for scoring).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Symmetry {
    None,
    /// Any rotation about the object's own z axis.
    AxialZ,
    /// Quarter turns about the object's own z axis (a cube on a table).
    QuarterTurnZ,
    /// Half turns about the object's own z axis: a charger with two like
    /// prongs, a knife whose blade and handle are centred boxes (it goes
    /// into its slot either way round).
    HalfTurnZ,
}

/// An object of a task, built in its own frame (z up, origin at the bottom
/// centre, so that it rests on the table at z = 0).
pub struct Part {
    pub name: &'static str,
    pub mesh: Mesh,
}

/// One pick-and-place step.
pub struct Step {
    pub object: &'static str,
    pub placement: &'static str,
    /// Object pose in the placement's frame at the goal.
    pub goal: Pose,
    /// TCP pose in the object's frame while held.
    pub grasp: Pose,
    /// Articulated: the object turns about this axis (a point and a
    /// direction in the placement's frame) instead of flying freely.
    pub hinge: Option<([f64; 3], [f64; 3])>,
}

pub struct Task {
    pub name: &'static str,
    pub description: &'static str,
    pub parts: Vec<Part>,
    pub steps: Vec<Step>,
    pub symmetry: Symmetry,
    /// Success tolerance, metres and degrees, from the task's clearance
    /// (what `mp-datasets score --per-task` judges by): the charger's
    /// prongs 2 mm, the knife's slot 5 mm, a cube stacked on a cube and a
    /// mug's 12 mm handle arm 5 mm, the rest 1 cm.
    pub tolerance: (f64, f64),
    /// Parts that start where the placement of an earlier step is (the
    /// articulated door starts in its frame), by name: (part, placement, pose in it).
    pub attached: Vec<(&'static str, &'static str, Pose)>,
}

impl Task {
    /// The task with each part scaled about its origin (the bottom centre)
    /// by a factor drawn uniformly in `1 ± jitter`, the expert's grasp of
    /// an object and the goals, hinges and attachments on a placement
    /// scaled with it: another copy of each object, handled as the task's
    /// own would be.
    pub fn resized(&self, jitter: f64, rng: &mut crate::rng::Rng) -> Task {
        let factors: Vec<f64> = self
            .parts
            .iter()
            .map(|_| rng.range(1.0 - jitter, 1.0 + jitter))
            .collect();
        let of = |name: &str| {
            self.parts
                .iter()
                .position(|p| p.name == name)
                .map_or(1.0, |i| factors[i])
        };
        let stretch = |p: &Pose, k: f64| {
            let mut q = *p;
            q.translation.vector *= k;
            q
        };
        Task {
            name: self.name,
            description: self.description,
            parts: self
                .parts
                .iter()
                .zip(&factors)
                .map(|(p, k)| Part {
                    name: p.name,
                    mesh: Mesh {
                        vertices: p
                            .mesh
                            .vertices
                            .iter()
                            .map(|v| [v[0] * *k as f32, v[1] * *k as f32, v[2] * *k as f32])
                            .collect(),
                        ..p.mesh.clone()
                    },
                })
                .collect(),
            steps: self
                .steps
                .iter()
                .map(|s| Step {
                    object: s.object,
                    placement: s.placement,
                    goal: stretch(&s.goal, of(s.placement)),
                    grasp: stretch(&s.grasp, of(s.object)),
                    hinge: s.hinge.map(|(p, d)| (p.map(|x| x * of(s.placement)), d)),
                })
                .collect(),
            symmetry: self.symmetry,
            tolerance: self.tolerance,
            attached: self
                .attached
                .iter()
                .map(|(part, parent, pose)| (*part, *parent, stretch(pose, of(parent))))
                .collect(),
        }
    }
}

fn mesh(texture: f64) -> Mesh {
    Mesh {
        texture,
        ..Default::default()
    }
}

fn t(x: f64, y: f64, z: f64) -> Pose {
    Pose::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
}

fn rot(axis: Vector3<f64>, angle: f64) -> Pose {
    Pose::from_parts(
        Translation3::identity(),
        UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle),
    )
}

/// A top-down grasp `height` above the object's origin, fingers closing
/// along the object's `x` (TCP z points down, TCP y along object x).
fn top_grasp(height: f64) -> Pose {
    t(0.0, 0.0, height)
        * rot(Vector3::z(), std::f64::consts::FRAC_PI_2)
        * rot(Vector3::x(), std::f64::consts::PI)
}

pub fn task_names() -> &'static [&'static str] {
    &[
        "phone-on-base",
        "stack-wine",
        "plug-charger",
        "insert-knife",
        "put-plate",
        "slide-roll",
        "stack-blocks",
        "open-door",
        "mug-on-coaster",
    ]
}

pub fn task(name: &str) -> Option<Task> {
    use std::f64::consts::{FRAC_PI_2, PI};
    Some(match name {
        "phone-on-base" => {
            let mut phone = mesh(0.02);
            phone.add_box([0.0, 0.0, 0.005], [0.035, 0.07, 0.005], [30, 30, 40]);
            phone.add_box([0.015, 0.05, 0.0115], [0.012, 0.012, 0.0015], [180, 180, 190]);
            let mut base = mesh(0.04);
            base.add_box([0.0, 0.0, 0.01], [0.05, 0.09, 0.01], [220, 220, 225]);
            base.add_box([0.0, 0.085, 0.04], [0.05, 0.008, 0.03], [200, 60, 60]);
            Task {
                name: "phone-on-base",
                description: "put the phone on its base",
                parts: vec![
                    Part {
                        name: "phone",
                        mesh: phone,
                    },
                    Part {
                        name: "base",
                        mesh: base,
                    },
                ],
                steps: vec![Step {
                    object: "phone",
                    placement: "base",
                    goal: t(0.0, -0.005, 0.02),
                    grasp: top_grasp(0.01),
                    hinge: None,
                }],
                symmetry: Symmetry::None,
                tolerance: (0.01, 10.0),
                attached: vec![],
            }
        }
        "stack-wine" => {
            let mut bottle = mesh(0.03);
            bottle.add_cylinder([0.0, 0.0, 0.0], 0.035, 0.19, 28, [40, 110, 50]);
            bottle.add_cylinder([0.0, 0.0, 0.08], 0.036, 0.05, 28, [230, 220, 190]);
            bottle.add_cylinder([0.0, 0.0, 0.19], 0.013, 0.07, 16, [40, 110, 50]);
            let mut rack = mesh(0.05);
            rack.add_box([0.0, 0.0, 0.005], [0.13, 0.05, 0.005], [140, 90, 50]);
            for x in [-0.125, -0.045, 0.045, 0.125] {
                rack.add_box([x, 0.0, 0.07], [0.005, 0.05, 0.06], [150, 100, 55]);
            }
            Task {
                name: "stack-wine",
                description: "put the wine bottle into the middle slot of the rack",
                parts: vec![
                    Part {
                        name: "bottle",
                        mesh: bottle,
                    },
                    Part {
                        name: "rack",
                        mesh: rack,
                    },
                ],
                steps: vec![Step {
                    object: "bottle",
                    placement: "rack",
                    goal: t(0.0, 0.0, 0.01),
                    grasp: top_grasp(0.245),
                    hinge: None,
                }],
                symmetry: Symmetry::AxialZ,
                tolerance: (0.01, 10.0),
                attached: vec![],
            }
        }
        "plug-charger" => {
            let mut charger = mesh(0.02);
            charger.add_box([0.0, 0.0, 0.03], [0.02, 0.025, 0.015], [235, 235, 235]);
            charger.add_box([0.0, 0.0, 0.05], [0.008, 0.01, 0.005], [90, 90, 90]);
            for x in [-0.009, 0.009] {
                charger.add_box([x, 0.0, 0.0075], [0.0015, 0.004, 0.0075], [200, 170, 60]);
            }
            let mut socket = mesh(0.03);
            socket.add_box([0.0, 0.0, 0.02], [0.045, 0.045, 0.02], [240, 240, 230]);
            socket.add_box([0.0, 0.0, 0.0405], [0.02, 0.02, 0.0005], [60, 60, 60]);
            Task {
                name: "plug-charger",
                description: "plug the charger into the socket",
                parts: vec![
                    Part {
                        name: "charger",
                        mesh: charger,
                    },
                    Part {
                        name: "socket",
                        mesh: socket,
                    },
                ],
                steps: vec![Step {
                    object: "charger",
                    placement: "socket",
                    goal: t(0.0, 0.0, 0.026),
                    grasp: top_grasp(0.045),
                    hinge: None,
                }],
                symmetry: Symmetry::HalfTurnZ,
                tolerance: (0.002, 5.0),
                attached: vec![],
            }
        }
        "insert-knife" => {
            let mut knife = mesh(0.03);
            knife.add_box([0.0, 0.0, 0.06], [0.012, 0.0015, 0.06], [200, 200, 210]);
            knife.add_box([0.0, 0.0, 0.16], [0.014, 0.01, 0.04], [60, 35, 20]);
            let mut block = mesh(0.05);
            block.add_box([0.0, 0.0, 0.05], [0.06, 0.04, 0.05], [170, 120, 70]);
            block.add_box([0.0, 0.0, 0.1005], [0.015, 0.003, 0.0005], [20, 20, 20]);
            Task {
                name: "insert-knife",
                description: "put the knife into the slot of the knife block",
                parts: vec![
                    Part {
                        name: "knife",
                        mesh: knife,
                    },
                    Part {
                        name: "knife block",
                        mesh: block,
                    },
                ],
                steps: vec![Step {
                    object: "knife",
                    placement: "knife block",
                    goal: t(0.0, 0.0, 0.04),
                    grasp: top_grasp(0.19),
                    hinge: None,
                }],
                symmetry: Symmetry::HalfTurnZ,
                tolerance: (0.005, 8.0),
                attached: vec![],
            }
        }
        "put-plate" => {
            let mut disc = mesh(0.03);
            disc.add_cylinder([0.0, 0.0, -0.0075], 0.1, 0.015, 36, [230, 230, 240]);
            disc.add_cylinder([0.0, 0.0, 0.0075], 0.05, 0.001, 24, [60, 90, 180]);
            let mut plate = mesh(0.03);
            // Standing on its rim: the disc's axis along the plate's y.
            plate.add_mesh(&disc, &(t(0.0, 0.0, 0.1) * rot(Vector3::x(), FRAC_PI_2)));
            let mut rack = mesh(0.05);
            rack.add_box([0.0, 0.0, 0.005], [0.08, 0.12, 0.005], [120, 120, 130]);
            for y in [-0.075, -0.025, 0.025, 0.075] {
                for x in [-0.05, 0.05] {
                    rack.add_cylinder([x, y, 0.01], 0.005, 0.1, 10, [150, 150, 160]);
                }
            }
            Task {
                name: "put-plate",
                description: "put the plate between the middle spokes of the rack",
                parts: vec![
                    Part {
                        name: "plate",
                        mesh: plate,
                    },
                    Part {
                        name: "dish rack",
                        mesh: rack,
                    },
                ],
                steps: vec![Step {
                    object: "plate",
                    placement: "dish rack",
                    goal: t(0.0, 0.0, 0.01),
                    grasp: t(0.0, 0.0, 0.19) * rot(Vector3::x(), PI),
                    hinge: None,
                }],
                symmetry: Symmetry::None,
                tolerance: (0.01, 10.0),
                attached: vec![],
            }
        }
        "slide-roll" => {
            let mut roll = mesh(0.03);
            roll.add_cylinder([0.0, 0.0, 0.0], 0.03, 0.1, 28, [245, 245, 240]);
            roll.add_cylinder([0.0, 0.0, 0.1], 0.012, 0.001, 16, [150, 120, 80]);
            let mut stand = mesh(0.05);
            stand.add_cylinder([0.0, 0.0, 0.0], 0.05, 0.015, 28, [90, 60, 40]);
            stand.add_cylinder([0.0, 0.0, 0.015], 0.009, 0.13, 12, [110, 75, 50]);
            Task {
                name: "slide-roll",
                description: "slide the roll onto the holder",
                parts: vec![
                    Part {
                        name: "roll",
                        mesh: roll,
                    },
                    Part {
                        name: "holder",
                        mesh: stand,
                    },
                ],
                steps: vec![Step {
                    object: "roll",
                    placement: "holder",
                    goal: t(0.0, 0.0, 0.015),
                    grasp: top_grasp(0.09),
                    hinge: None,
                }],
                symmetry: Symmetry::AxialZ,
                tolerance: (0.01, 10.0),
                attached: vec![],
            }
        }
        "stack-blocks" => {
            let mut red = mesh(0.02);
            red.add_box([0.0, 0.0, 0.02], [0.02, 0.02, 0.02], [210, 50, 40]);
            let mut blue = mesh(0.02);
            blue.add_box([0.0, 0.0, 0.02], [0.02, 0.02, 0.02], [40, 70, 210]);
            let mut pad = mesh(0.04);
            pad.add_box([0.0, 0.0, 0.003], [0.05, 0.05, 0.003], [240, 200, 40]);
            Task {
                name: "stack-blocks",
                description: "put the red block on the pad, then the blue block on the red one",
                parts: vec![
                    Part {
                        name: "red block",
                        mesh: red,
                    },
                    Part {
                        name: "blue block",
                        mesh: blue,
                    },
                    Part {
                        name: "pad",
                        mesh: pad,
                    },
                ],
                steps: vec![
                    Step {
                        object: "red block",
                        placement: "pad",
                        goal: t(0.0, 0.0, 0.006),
                        grasp: top_grasp(0.03),
                        hinge: None,
                    },
                    Step {
                        object: "blue block",
                        placement: "red block",
                        goal: t(0.0, 0.0, 0.04),
                        grasp: top_grasp(0.03),
                        hinge: None,
                    },
                ],
                // Plain cubes: a quarter turn about the vertical gives the same
                // grasp and the same stack.
                symmetry: Symmetry::QuarterTurnZ,
                tolerance: (0.005, 10.0),
                attached: vec![],
            }
        }
        "open-door" => {
            // Door: hinge along its frame-side edge (origin), 20 cm wide.
            let mut door = mesh(0.04);
            door.add_box([0.1, 0.0, 0.13], [0.1, 0.006, 0.12], [180, 130, 80]);
            door.add_box([0.17, -0.025, 0.13], [0.006, 0.018, 0.025], [40, 40, 40]);
            let mut frame = mesh(0.05);
            frame.add_box([-0.01, 0.0, 0.14], [0.01, 0.02, 0.14], [100, 100, 110]);
            frame.add_box([0.21, 0.0, 0.14], [0.01, 0.02, 0.14], [100, 100, 110]);
            frame.add_box([0.1, 0.0, 0.285], [0.12, 0.02, 0.005], [100, 100, 110]);
            frame.add_box([0.1, 0.03, 0.005], [0.12, 0.05, 0.005], [100, 100, 110]);
            let closed = t(0.0, 0.0, 0.005);
            let angle = 70f64.to_radians();
            Task {
                name: "open-door",
                description: "open the door",
                parts: vec![
                    Part {
                        name: "door",
                        mesh: door,
                    },
                    Part {
                        name: "door frame",
                        mesh: frame,
                    },
                ],
                steps: vec![Step {
                    object: "door",
                    placement: "door frame",
                    goal: closed * rot(Vector3::z(), -angle),
                    // From the front (-y), TCP z into the handle.
                    grasp: t(0.17, -0.04, 0.13) * rot(Vector3::x(), -FRAC_PI_2),
                    hinge: Some(([0.0, 0.0, 0.0], [0.0, 0.0, 1.0])),
                }],
                symmetry: Symmetry::None,
                tolerance: (0.01, 10.0),
                attached: vec![("door", "door frame", closed)],
            }
        }
        "mug-on-coaster" => {
            // A round body whose only asymmetry is its handle: the grasp
            // is on the handle's top arm (12 mm across, about 5 px to a
            // camera at 0.7 m, so a stereo camera loses it from some
            // angles), and the yaw of everything follows from where the
            // handle is.
            let mut mug = mesh(0.03);
            mug.add_cylinder([0.0, 0.0, 0.0], 0.04, 0.09, 32, [235, 235, 225]);
            for z in [0.025, 0.07] {
                mug.add_box([0.052, 0.0, z], [0.014, 0.006, 0.005], [200, 60, 50]);
            }
            mug.add_box([0.07, 0.0, 0.0475], [0.005, 0.006, 0.0275], [200, 60, 50]);
            // A coaster with a back rest, so that the placement has a yaw.
            let mut coaster = mesh(0.04);
            coaster.add_box([0.0, 0.0, 0.004], [0.06, 0.06, 0.004], [90, 120, 160]);
            coaster.add_box([-0.055, 0.0, 0.02], [0.005, 0.06, 0.012], [70, 90, 130]);
            Task {
                name: "mug-on-coaster",
                description: "put the mug on the coaster, handle away from the rest",
                parts: vec![
                    Part {
                        name: "mug",
                        mesh: mug,
                    },
                    Part {
                        name: "coaster",
                        mesh: coaster,
                    },
                ],
                steps: vec![Step {
                    object: "mug",
                    placement: "coaster",
                    goal: t(0.005, 0.0, 0.008),
                    // Fingers straddle the top arm (closing along the
                    // mug's y), TCP z down onto it.
                    grasp: t(0.052, 0.0, 0.07) * rot(Vector3::x(), PI),
                    hinge: None,
                }],
                symmetry: Symmetry::None,
                tolerance: (0.005, 10.0),
                attached: vec![],
            }
        }
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_task_builds_with_its_step_parts() {
        for name in task_names() {
            let t = task(name).unwrap();
            assert_eq!(t.name, *name);
            for s in &t.steps {
                assert!(t.parts.iter().any(|p| p.name == s.object), "{name}: {}", s.object);
                assert!(
                    t.parts.iter().any(|p| p.name == s.placement),
                    "{name}: {}",
                    s.placement
                );
            }
            for p in &t.parts {
                assert!(p.mesh.area() > 0.0, "{name}: {}", p.name);
            }
        }
        assert!(task("nope").is_none());
    }

    /// A resized task's parts are each scaled by one factor within the
    /// jitter, and the expert's grasp and goal with their own part: the
    /// grasp stays on the object's surface, the goal on the placement's.
    #[test]
    fn a_resized_task_scales_each_part_with_what_is_done_to_it() {
        let extent = |m: &Mesh| {
            let z = m.vertices.iter().map(|v| v[2] as f64);
            z.clone().fold(f64::MIN, f64::max) - z.fold(f64::MAX, f64::min)
        };
        for name in ["plug-charger", "stack-blocks", "mug-on-coaster"] {
            let t = task(name).unwrap();
            let r = t.resized(0.2, &mut crate::rng::Rng::new(7));
            let factor = |part: &str| {
                let i = t.parts.iter().position(|p| p.name == part).unwrap();
                extent(&r.parts[i].mesh) / extent(&t.parts[i].mesh)
            };
            let mut distinct = Vec::new();
            for p in &t.parts {
                let k = factor(p.name);
                assert!((0.8..=1.2).contains(&k), "{name}/{}: {k}", p.name);
                distinct.push(k);
            }
            assert!(
                distinct.windows(2).any(|w| (w[0] - w[1]).abs() > 1e-3),
                "{name}: {distinct:?}"
            );
            for (s, q) in t.steps.iter().zip(&r.steps) {
                let g = q.grasp.translation.vector.norm() / s.grasp.translation.vector.norm();
                assert!(
                    (g - factor(s.object)).abs() < 1e-4,
                    "{name}: grasp {g} against {}",
                    factor(s.object)
                );
                let h = q.goal.translation.vector.norm() / s.goal.translation.vector.norm();
                assert!(
                    (h - factor(s.placement)).abs() < 1e-4,
                    "{name}: goal {h} against {}",
                    factor(s.placement)
                );
                assert_eq!(q.grasp.rotation, s.grasp.rotation);
            }
            // The same seed, the same copies.
            let again = t.resized(0.2, &mut crate::rng::Rng::new(7));
            assert_eq!(again.parts[0].mesh.vertices, r.parts[0].mesh.vertices);
        }
    }
}
