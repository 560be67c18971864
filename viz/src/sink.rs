//! Where a recording goes, and the layout it opens in.

use std::path::PathBuf;

use rerun::RecordingStream;
use rerun::blueprint::{
    BarChartView, Blueprint, BlueprintActivation, ContainerLike, Horizontal, Spatial3DView, TextLogView,
    TimeSeriesView, Vertical,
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

/// Opens a recording for `application` (shown in the viewer's title) and
/// sends `layout` as its blueprint.
pub fn open(application: &'static str, sink: &Sink, layout: Layout) -> Result<RecordingStream, VizError> {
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
    blueprint(layout)
        .send(&rec, BlueprintActivation::default())
        .map_err(|source| VizError::Rerun {
            what: "sending the blueprint".into(),
            source,
        })?;
    Ok(rec)
}

/// Flushes what was logged; a file sink is complete afterwards.
pub fn finish(rec: &RecordingStream, what: &str) -> Result<(), VizError> {
    rec.flush_blocking().map_err(|e| VizError::Flush {
        path: what.to_owned(),
        message: e.to_string(),
    })
}

/// The views a recording opens with.
#[derive(Clone, Copy, Debug)]
pub enum Layout {
    /// The scene and predictions beside the match, with fitness and log.
    Inference,
    /// Demo samples of a library.
    Library,
}

fn blueprint(layout: Layout) -> Blueprint {
    let root: ContainerLike = match layout {
        Layout::Inference => Horizontal::new([
            Spatial3DView::new("scene and predicted TCP poses")
                .with_origin("world")
                .with_contents(["world/scene/**", "world/predicted/**", "world/expert/**"])
                .into(),
            Spatial3DView::new("match: observed parts over the demo's P_ab")
                .with_origin("world")
                .with_contents(["world/match/**"])
                .into(),
            Vertical::new([
                TimeSeriesView::new("fitness of the chosen demo")
                    .with_origin("fitness")
                    .into(),
                BarChartView::new("candidates: pick")
                    .with_origin("candidates/pick")
                    .into(),
                BarChartView::new("candidates: place")
                    .with_origin("candidates/place")
                    .into(),
                TextLogView::new("log").with_origin("log").into(),
            ])
            .into(),
        ])
        .with_column_shares([2.0, 2.0, 1.0])
        .into(),
        Layout::Library => Horizontal::new([
            Spatial3DView::new("demo sample P_ab")
                .with_origin("world")
                .with_contents(["world/**"])
                .into(),
            TextLogView::new("samples").with_origin("log").into(),
        ])
        .with_column_shares([3.0, 1.0])
        .into(),
    };
    Blueprint::new(root)
}
