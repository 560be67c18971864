//! Where a recording goes, and the layout it opens in.

use std::path::PathBuf;

use rerun::RecordingStream;
use rerun::blueprint::components::PanelState;
use rerun::blueprint::{
    Blueprint, BlueprintActivation, BlueprintPanel, ContainerLike, Grid, Horizontal, SelectionPanel,
    Spatial2DView, Spatial3DView, Tabs, TextDocumentView, TextLogView, TimePanel, TimeSeriesView, Vertical,
};

#[derive(Debug, thiserror::Error)]
pub enum VizError {
    #[error("{what}: {source}")]
    Rerun {
        what: String,
        #[source]
        source: rerun::RecordingStreamError,
    },
    #[error("{path}: {message}")]
    Flush { path: String, message: String },
}

/// Where to send a recording.
#[derive(Clone, Debug)]
pub enum Sink {
    /// Write an .rrd file.
    File(PathBuf),
    /// Start a viewer (`rerun` on PATH) and stream to it.
    Spawn,
    /// Stream to a running viewer at this gRPC URL
    /// (e.g. `rerun+http://127.0.0.1:9876/proxy`).
    Connect(String),
}

/// Opens a recording for `application` (shown in the viewer's title).
/// Its blueprint goes with [`finish`], once the cameras are known.
pub fn open(application: &'static str, sink: &Sink) -> Result<RecordingStream, VizError> {
    let b = rerun::RecordingStreamBuilder::new(application);
    let (rec, what) = match sink {
        Sink::File(p) => (b.save(p), p.display().to_string()),
        Sink::Spawn => (b.spawn(), "spawning the Rerun viewer".to_owned()),
        Sink::Connect(url) => (b.connect_grpc_opts(url.clone()), format!("connecting to {url}")),
    };
    let rec = rec.map_err(|source| VizError::Rerun {
        what: what.clone(),
        source,
    })?;
    rec.log_static("world", &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())
        .map_err(|source| VizError::Rerun { what, source })?;
    Ok(rec)
}

/// Sends `layout` as the recording's blueprint and flushes what was
/// logged; a file sink is complete afterwards.
pub fn finish(rec: &RecordingStream, what: &str, layout: &Layout) -> Result<(), VizError> {
    blueprint(layout)
        .send(rec, BlueprintActivation::default())
        .map_err(|source| VizError::Rerun {
            what: "sending the blueprint".into(),
            source,
        })?;
    rec.flush_blocking().map_err(|e| VizError::Flush {
        path: what.to_owned(),
        message: e.to_string(),
    })
}

/// The views a recording opens with.
#[derive(Clone, Debug)]
pub enum Layout {
    /// The scene and the grippers over the cameras' views; the match, the
    /// candidates and the log beside them. `cameras` are the camera
    /// entities' names (under `world/cameras/`).
    Inference { cameras: Vec<String> },
    /// Demo samples of a library, and the frames they were cut from:
    /// (view name, entity of a camera's image).
    Library { cameras: Vec<(String, String)> },
    /// Recordings inspected (`mp-ingest --inspect --rerun`): the segmented
    /// scene over the cameras' views, the instance list beside them.
    Inspection { cameras: Vec<String> },
}

/// Per camera (name, image entity): its colour under the mask in one tab
/// and its depth in another (a depth image drawn with the colour tints
/// it), the cameras in a grid about as wide as it is tall.
fn camera_grid(views: Vec<(String, String)>) -> Option<ContainerLike> {
    if views.is_empty() {
        return None;
    }
    // Up to three cameras side by side; more in a square-ish grid.
    let columns = if views.len() <= 3 {
        views.len() as u32
    } else {
        (views.len() as f64).sqrt().ceil() as u32
    };
    let cells: Vec<ContainerLike> = views
        .into_iter()
        .map(|(name, origin)| {
            Tabs::new([
                Spatial2DView::new(name.clone())
                    .with_origin(origin.as_str())
                    .with_contents([format!("{origin}/rgb"), format!("{origin}/mask")])
                    .into(),
                Spatial2DView::new(format!("{name} depth"))
                    .with_origin(origin.as_str())
                    .with_contents([format!("{origin}/depth")])
                    .into(),
            ])
            .into()
        })
        .collect();
    Some(Grid::new(cells).with_grid_columns(columns).into())
}

/// A scene view over the camera grid of `cameras` (entities under
/// `world/cameras/`), or the scene alone without cameras.
fn over_cameras(scene: ContainerLike, cameras: &[String]) -> ContainerLike {
    let grid = camera_grid(
        cameras
            .iter()
            .map(|c| (c.clone(), format!("world/cameras/{c}/image")))
            .collect(),
    );
    match grid {
        Some(g) => Vertical::new([scene, g]).with_row_shares([3.0, 2.0]).into(),
        None => scene,
    }
}

fn blueprint(layout: &Layout) -> Blueprint {
    let root: ContainerLike = match layout {
        Layout::Inference { cameras } => {
            // The scene view holds the parts and the grippers only: the
            // viewer frames a view on its contents, and the cameras a metre
            // away would shrink the workspace to a corner.
            let scene: ContainerLike =
                Spatial3DView::new("scene: observed parts, predicted (orange) and expert (green) grippers")
                    .with_origin("world")
                    .with_contents(["world/scene/**", "world/predicted/**", "world/expert/**"])
                    .into();
            let left = over_cameras(scene, cameras);
            let right: ContainerLike = Vertical::new([
                Spatial3DView::new("match: observed parts over the demo's P_ab")
                    .with_origin("world")
                    .with_contents(["world/match/**"])
                    .into(),
                Tabs::new([
                    TextDocumentView::new("candidates")
                        .with_origin("candidates")
                        .into(),
                    TimeSeriesView::new("fitness of the chosen demo")
                        .with_origin("fitness")
                        .into(),
                ])
                .into(),
                TextLogView::new("log").with_origin("log").into(),
            ])
            .with_row_shares([5.0, 4.0, 2.0])
            .into();
            Horizontal::new([left, right])
                .with_column_shares([3.0, 2.0])
                .into()
        }
        Layout::Inspection { cameras } => {
            let scene: ContainerLike = Spatial3DView::new(
                "scene: instances in their own colours, the plane's band (grey), the gripper's points (magenta)",
            )
            .with_origin("world")
            .with_contents(["world/scene/**"])
            .into();
            let left = over_cameras(scene, cameras);
            let log: ContainerLike = TextLogView::new("instances").with_origin("log").into();
            Horizontal::new([left, log]).with_column_shares([3.0, 2.0]).into()
        }
        Layout::Library { cameras } => {
            let scene: ContainerLike = Spatial3DView::new("demo sample P_ab")
                .with_origin("world")
                .with_contents(["world/**"])
                .into();
            let log: ContainerLike = TextLogView::new("samples").with_origin("log").into();
            match camera_grid(cameras.clone()) {
                Some(g) => Vertical::new([scene, g, log])
                    .with_row_shares([4.0, 3.0, 1.5])
                    .into(),
                None => Vertical::new([scene, log]).with_row_shares([4.0, 1.0]).into(),
            }
        }
    };
    // The views get the room: the blueprint tree and the selection panel
    // fold away, the time panel shrinks to its scrubber.
    Blueprint::new(root)
        .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
        .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
        .with_time_panel(TimePanel::new().with_state(PanelState::Collapsed))
}
