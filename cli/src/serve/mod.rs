//! `mp-serve`: the policy held in memory and served over a WebSocket, in
//! openpi's convention (msgpack, numpy arrays as `msgpack_numpy` packs
//! them, the server's metadata as the first message, errors as text
//! frames), so that openpi's `WebsocketClientPolicy` and our Python client
//! can call `infer(obs)` on it. The protocol is `docs/serving.md`.
//!
//! - [`msgpack`]: the values and arrays on the wire, read with every
//!   length checked against the bytes behind it.
//! - [`Served`]: a loaded library, its metadata, and [`Served::infer`]:
//!   one request to one reply, through the same `predict_step` as
//!   `mp-infer`.
//! - [`serve`]: the listener: a thread per connection up to a limit,
//!   `GET /healthz` on the same port, bounded messages, read timeouts.
//! - [`replay`]: a recorded session streamed to a server step by step.
//! - [`load`]: the load generator (latency percentiles, throughput, faults).

pub mod camera;
pub mod load;
pub mod msgpack;
pub mod replay;

use std::collections::BTreeMap;
use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, RwLock};
use std::time::{Duration, Instant};

use mp_infer::policy::{DemoBank, PolicyConfig, Prediction, predict_step};
use mp_library::{Phase, PointCloud, Pose};

use msgpack::{NdArray, Value};

/// A loaded library and what a client is told of it.
pub struct Served {
    pub bank: DemoBank,
    pub cfg: PolicyConfig,
    pub library: PathBuf,
    /// The library's files and their sizes and times when it was read
    /// (what `--watch` compares).
    pub stamp: Vec<(PathBuf, u64, Option<std::time::SystemTime>)>,
}

/// The library's parquet files, sizes and modification times.
pub fn stamp(library: &Path) -> Vec<(PathBuf, u64, Option<std::time::SystemTime>)> {
    let mut out = Vec::new();
    let mut dirs = vec![library.to_owned()];
    while let Some(d) = dirs.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let Ok(m) = e.metadata() else { continue };
            if m.is_dir() {
                dirs.push(e.path());
            } else if e.path().extension().is_some_and(|x| x == "parquet") {
                out.push((e.path(), m.len(), m.modified().ok()));
            }
        }
    }
    out.sort();
    out
}

impl Served {
    /// Reads the library; a library with unreadable files or no demos is
    /// refused (a reload then keeps the one that was serving).
    pub fn load(library: &Path, cfg: &PolicyConfig) -> Result<Served, String> {
        let stamp = stamp(library);
        let lib = mp_library::store::Library::new(library);
        let (samples, unreadable) = lib
            .readable()
            .map_err(|e| format!("reading the library {}: {e}", library.display()))?;
        if let Some(e) = unreadable.first() {
            return Err(format!("{}: {e}", library.display()));
        }
        if samples.is_empty() {
            return Err(format!(
                "{}: the library is empty (mp-ingest adds demos)",
                library.display()
            ));
        }
        let bank = DemoBank::new(samples, cfg);
        bank.prepare(cfg);
        Ok(Served {
            bank,
            cfg: cfg.clone(),
            library: library.to_owned(),
            stamp,
        })
    }

    /// The first message of every connection: the tasks with their steps,
    /// the demos per key, the versions.
    pub fn metadata(&self) -> Value {
        let tasks = self
            .bank
            .tasks()
            .into_iter()
            .map(|t| {
                let steps = self
                    .bank
                    .steps_of(&t)
                    .into_iter()
                    .map(|(step, object, placement)| {
                        Value::Map(vec![
                            (Value::str("step"), Value::UInt(step as u64)),
                            (Value::str("object"), Value::str(object)),
                            (Value::str("placement"), Value::str(placement)),
                        ])
                    })
                    .collect();
                (Value::str(t), Value::Array(steps))
            })
            .collect();
        let demos = self
            .bank
            .by_key
            .iter()
            .map(|(k, d)| (Value::str(k.clone()), Value::UInt(d.len() as u64)))
            .collect();
        Value::Map(vec![
            (Value::str("server"), Value::str("matchpolicy")),
            (Value::str("version"), Value::str(env!("CARGO_PKG_VERSION"))),
            (Value::str("protocol"), Value::UInt(PROTOCOL)),
            (Value::str("tasks"), Value::Map(tasks)),
            (Value::str("demos_per_key"), Value::Map(demos)),
        ])
    }

    /// One request (a msgpack map, see `docs/serving.md`) to its reply;
    /// `Err` is the reason a request is refused, sent as a text frame.
    /// Instance ids are the request's own; [`Served::infer_in`] carries
    /// them across an episode's steps.
    pub fn infer(&self, request: &[u8]) -> Result<Value, String> {
        self.infer_in(request, &mut Episode::default())
    }

    /// [`Served::infer`] within an episode (see [`Episode`]). Step 1
    /// starts an episode afresh.
    pub fn infer_in(&self, request: &[u8], episode: &mut Episode) -> Result<Value, String> {
        let t0 = Instant::now();
        let req = parse(request)?;
        let steps = self.bank.steps_of(&req.task);
        if steps.is_empty() {
            return Err(format!(
                "task '{}' is not in the library (it holds: {})",
                req.task,
                self.bank.tasks().join(", ")
            ));
        }
        let Some((_, object, placement)) = steps.iter().find(|(s, _, _)| *s == req.step) else {
            return Err(format!(
                "task '{}' has no step {} (it has {})",
                req.task,
                req.step,
                steps.len()
            ));
        };
        let decoded = t0.elapsed().as_secs_f64() * 1e3;
        let t1 = Instant::now();
        let mut choice = None;
        let (ob, pl) = match req.parts {
            Parts::Clouds(o, p) => (o, p),
            Parts::Cameras(mut views, Some(labels), _) => {
                let voxel = self.cfg.registration.voxel;
                let front = mp_ingest::clouds::FrontEnd::from_env();
                let (clouds, _, _) = mp_ingest::clouds::fuse_views(
                    &mut views,
                    &mp_ingest::Profile::default(),
                    voxel,
                    &front,
                    false,
                );
                // A labelled part the hand hides is taken from its
                // fullest sighting in the episode's earlier requests, where
                // no step since moved it (as `mp-infer` takes it).
                if req.step <= 1 {
                    episode.seen.clear();
                    episode.moved.clear();
                }
                let seen = &mut episode.seen;
                let previous = steps.iter().find(|(s, _, _)| s + 1 == req.step);
                let moved = episode
                    .moved
                    .get(&(req.step.saturating_sub(1)))
                    .copied()
                    .or_else(|| {
                        previous.and_then(|(_, o, _)| labels.iter().find(|(_, n)| n == o).map(|(id, _)| *id))
                    });
                if let Some(id) = moved {
                    seen.remove(&id);
                }
                let clouds = mp_ingest::demos::with_hidden(&[seen.clone(), clouds], 1, &[]);
                for (id, c) in &clouds {
                    if seen.get(id).is_none_or(|s| c.len() > s.len()) {
                        seen.insert(*id, c.clone());
                    }
                }
                // A label shared by several instances is resolved by the
                // demos' looks, as `mp-infer` resolves it.
                let named = mp_infer::identity::by_label(
                    &self.bank,
                    &req.task,
                    req.step,
                    object,
                    placement,
                    &labels.iter().cloned().collect(),
                    &clouds,
                )
                .map_err(|e| e.to_string())?;
                episode.moved.insert(req.step, named.object);
                choice = named.choice.map(|c| (c.object, c.placement, c.margin));
                match (clouds.get(&named.object), clouds.get(&named.placement)) {
                    (Some(o), Some(p)) => (o.clone(), p.clone()),
                    _ => return Err("the chosen instances are not in the scene".into()),
                }
            }
            Parts::Cameras(mut views, None, gripper) => {
                // No masks: the scene split from geometry, and the step's
                // parts chosen among its instances by the demos' looks.
                let voxel = self.cfg.registration.voxel;
                let front = mp_ingest::clouds::FrontEnd::from_env();
                let (tcp, opening) = gripper.map_or((None, 0.08), |(p, o)| (Some(p), o));
                let profile = mp_ingest::Profile::default();
                let parts =
                    mp_ingest::clouds::segment_views(&mut views, &profile, voxel, &front, tcp, opening)
                        .map_err(|e| e.to_string())?;
                if req.step <= 1 {
                    episode.seen.clear();
                }
                let parts = mp_ingest::segment::carry_ids(&episode.seen, parts);
                episode.seen.clone_from(&parts);
                let c =
                    mp_infer::identity::choose(&self.bank, &req.task, req.step, object, placement, &parts)
                        .map_err(|e| e.to_string())?;
                choice = Some((c.object, c.placement, c.margin));
                match (parts.get(&c.object), parts.get(&c.placement)) {
                    (Some(o), Some(p)) => (o.clone(), p.clone()),
                    _ => return Err("the chosen instances are not in the scene".into()),
                }
            }
        };
        let perceive_ms = t1.elapsed().as_secs_f64() * 1e3;
        let t2 = Instant::now();
        let preds = predict_step(&self.bank, &self.cfg, req.step, object, placement, &ob, &pl);
        let infer_ms = t2.elapsed().as_secs_f64() * 1e3;
        let mut r = reply(
            &req.task,
            req.step,
            object,
            placement,
            &preds,
            [decoded, perceive_ms, infer_ms],
        );
        if let (Value::Map(m), Some((o, p, margin))) = (&mut r, choice) {
            m.push((Value::str("object_instance"), Value::UInt(o as u64)));
            m.push((Value::str("placement_instance"), Value::UInt(p as u64)));
            m.push((Value::str("choice_margin"), Value::F64(margin)));
        }
        Ok(r)
    }
}

/// What a connection's episode carries from step to step.
#[derive(Debug, Default)]
pub struct Episode {
    /// The instances of the episode's last mask-free camera request: an
    /// instance that has not moved since keeps its id (as across
    /// `mp-infer`'s steps), so a client can follow the parts from step to
    /// step. Of masked requests, each labelled part's fullest sighting
    /// since it last moved, for the parts the hand hides
    /// (`demos::with_hidden`).
    pub seen: BTreeMap<u32, PointCloud>,
    /// The instance each masked step took for its object, by step: what
    /// the next step must not take from before (a label may name several).
    pub moved: BTreeMap<u32, u32>,
}

/// What a request observed: the step's segmented clouds, or the cameras.
pub enum Parts {
    Clouds(PointCloud, PointCloud),
    /// The views, their masks' labels (`None`: no masks), and the
    /// gripper's TCP pose and opening (metres) where given.
    Cameras(
        Vec<mp_ingest::perception::View>,
        Option<camera::Labels>,
        Option<(Pose, f64)>,
    ),
}

/// A request, decoded and checked.
pub struct Request {
    pub task: String,
    pub step: u32,
    pub parts: Parts,
}

/// Decodes and checks a request without a library: what the fuzz target
/// `serve_request` runs on any bytes.
pub fn parse(request: &[u8]) -> Result<Request, String> {
    let req = msgpack::decode(request)?;
    if !matches!(req, Value::Map(_)) {
        return Err("a request is a msgpack map (see docs/serving.md)".into());
    }
    let task = req
        .get("task")
        .or_else(|| req.get("prompt"))
        .and_then(Value::as_str)
        .ok_or("the request names no task ('task' or 'prompt')")?
        .to_owned();
    let step = match req.get("step") {
        None | Some(Value::Nil) => 1,
        Some(v) => v
            .as_u64()
            .and_then(|s| u32::try_from(s).ok())
            .filter(|&s| s >= 1)
            .ok_or("'step' is a step number from 1")?,
    };
    let parts = if req.get("cameras").is_some() {
        let (views, labels) = camera::views(&req)?;
        let tcp = camera::pose_of(&req, "tcp", "the gripper")?;
        let opening = match req.get("opening") {
            None | Some(Value::Nil) => None,
            Some(v) => Some(
                v.as_f64()
                    .filter(|o| o.is_finite() && *o >= 0.0)
                    .ok_or("'opening' is the gripper's opening in metres")?,
            ),
        };
        let gripper = tcp.map(|t| (t, opening.unwrap_or(0.08)));
        Parts::Cameras(views, labels, gripper)
    } else {
        Parts::Clouds(cloud(&req, "object")?, cloud(&req, "placement")?)
    };
    Ok(Request { task, step, parts })
}

/// The protocol's version, in the metadata.
pub const PROTOCOL: u64 = 1;

/// A part's cloud from `<part>_points` ((N, 3) float32 or float64,
/// metres, world frame), optional `<part>_colors` ((N, 3) uint8) and
/// `<part>_normals` ((N, 3), unit vectors toward the camera that saw each
/// point: the view hints `mp-infer`'s front end attaches).
fn cloud(req: &Value, part: &str) -> Result<PointCloud, String> {
    let array = |name: &str| -> Result<Option<(NdArray, Vec<f64>)>, String> {
        let key = format!("{part}_{name}");
        let Some(v) = req.get(&key) else { return Ok(None) };
        if *v == Value::Nil {
            return Ok(None);
        }
        let a = NdArray::from_value(v)
            .ok_or_else(|| format!("'{key}' is not a numpy array"))?
            .map_err(|e| format!("'{key}': {e}"))?;
        if a.shape.len() != 2 || a.shape[1] != 3 {
            return Err(format!("'{key}' has shape {:?}; (N, 3) is wanted", a.shape));
        }
        let v = a.to_f64().map_err(|e| format!("'{key}': {e}"))?;
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(format!("'{key}' has a non-finite value at row {}", i / 3));
        }
        Ok(Some((a, v)))
    };
    let (pa, p) = array("points")?.ok_or_else(|| format!("the request has no '{part}_points'"))?;
    let n = pa.shape[0];
    if !matches!(pa.dtype.as_str(), "<f4" | "<f8") {
        return Err(format!(
            "'{part}_points' is {}; float32 or float64 is wanted",
            pa.dtype
        ));
    }
    let triples = |v: &[f64]| {
        v.chunks_exact(3)
            .map(|c| [c[0] as f32, c[1] as f32, c[2] as f32])
            .collect::<Vec<_>>()
    };
    let colors = match array("colors")? {
        None => None,
        Some((a, v)) => {
            if a.shape[0] != n || !matches!(a.dtype.as_str(), "|u1" | "<u1") {
                return Err(format!(
                    "'{part}_colors' must be ({n}, 3) uint8, got {:?} {}",
                    a.shape, a.dtype
                ));
            }
            Some(
                v.chunks_exact(3)
                    .map(|c| [c[0] as u8, c[1] as u8, c[2] as u8])
                    .collect(),
            )
        }
    };
    let normals = match array("normals")? {
        None => None,
        Some((a, v)) => {
            if a.shape[0] != n {
                return Err(format!("'{part}_normals' has {} rows for {n} points", a.shape[0]));
            }
            Some(triples(&v))
        }
    };
    Ok(PointCloud {
        points: triples(&p),
        colors,
        normals,
    })
}

fn reply(task: &str, step: u32, object: &str, placement: &str, preds: &[Prediction], ms: [f64; 3]) -> Value {
    let mut m = vec![
        (Value::str("task"), Value::str(task)),
        (Value::str("step"), Value::UInt(step as u64)),
        (Value::str("object"), Value::str(object)),
        (Value::str("placement"), Value::str(placement)),
    ];
    let mut refusal = None;
    for phase in Phase::ALL {
        let p = preds.iter().find(|p| p.phase == phase);
        let name = phase.to_string();
        let tcp = p
            .and_then(|p| p.tcp)
            .filter(|t| t.to_homogeneous().iter().all(|x| x.is_finite()));
        if tcp.is_none() && refusal.is_none() {
            refusal = Some(
                p.and_then(|p| p.error.clone())
                    .unwrap_or_else(|| "no confident action".to_owned()),
            );
        }
        // With the rotation as the policy holds it (a unit quaternion):
        // rebuilt from it, a client's pose is the server's to the bit.
        match &tcp {
            Some(t) => m.extend(camera::pose_values(&name, t)),
            None => m.extend([
                (Value::str(name.clone()), Value::Nil),
                (Value::str(format!("{name}_quaternion")), Value::Nil),
            ]),
        }
        m.push((
            Value::str(format!("{name}_demo")),
            p.map_or(Value::Nil, |p| Value::str(p.demo.clone())),
        ));
        m.push((
            Value::str(format!("{name}_fitness")),
            p.map_or(Value::Nil, |p| Value::F64(p.fitness)),
        ));
    }
    m.push((Value::str("refusal"), refusal.map_or(Value::Nil, Value::Str)));
    m.push((
        Value::str("server_timing"),
        Value::Map(vec![
            (Value::str("decode_ms"), Value::F64(ms[0])),
            (Value::str("perceive_ms"), Value::F64(ms[1])),
            (Value::str("infer_ms"), Value::F64(ms[2])),
        ]),
    ));
    Value::Map(m)
}

/// What a server accepts.
#[derive(Clone, Debug)]
pub struct Limits {
    /// Largest WebSocket message, bytes: larger ones close the
    /// connection before they are read whole.
    pub max_message: usize,
    /// Connections served at once; more are answered 503 and closed.
    pub max_connections: usize,
    /// A client silent this long (mid-message or between requests) is
    /// disconnected.
    pub idle: Duration,
    /// Requests waiting for their turn; one more is refused ("busy"), so
    /// memory is bounded by this many decoded requests.
    pub max_queue: usize,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_message: 64 << 20,
            max_connections: 64,
            idle: Duration::from_secs(60),
            max_queue: 32,
        }
    }
}

/// Requests run one at a time, in arrival order. One request already
/// keeps both cores busy (43 ms on two threads against 77 ms on one, on
/// the 2-core machine), so running several at once adds no throughput,
/// and rayon's shared pool then served them unfairly: with 4 clients the
/// p99 was 11x the p50 (1.6 s against 0.1 s). A ticket queue keeps every
/// request's wait to the requests ahead of it.
#[derive(Default)]
pub struct Fifo {
    next: AtomicUsize,
    serving: std::sync::Mutex<usize>,
    turn: std::sync::Condvar,
}

impl Fifo {
    /// Runs `f` when every request that arrived before it is done; `None`
    /// (and `f` not run) when more than `limit` are already waiting.
    pub fn run<T>(&self, limit: usize, f: impl FnOnce() -> T) -> Option<T> {
        // A full queue refuses at once, without a ticket (two arrivals may
        // both pass and exceed it by one each: it bounds, not counts).
        {
            let serving = self.serving.lock().unwrap_or_else(|e| e.into_inner());
            if self.next.load(Ordering::SeqCst).saturating_sub(*serving) > limit {
                return None;
            }
        }
        let ticket = self.next.fetch_add(1, Ordering::SeqCst);
        let mut serving = self.serving.lock().unwrap_or_else(|e| e.into_inner());
        while *serving != ticket {
            serving = self.turn.wait(serving).unwrap_or_else(|e| e.into_inner());
        }
        drop(serving);
        let out = f();
        let mut serving = self.serving.lock().unwrap_or_else(|e| e.into_inner());
        *serving += 1;
        self.turn.notify_all();
        Some(out)
    }
}

/// How often a waiting connection looks at the stop flag.
const TICK: Duration = Duration::from_millis(250);

/// The library being served; a reload swaps the `Arc`, and requests in
/// flight finish on the one they started with.
pub type Shared = Arc<RwLock<Arc<Served>>>;

/// Accepts connections until `stop` is set, each on its own thread.
pub fn serve(
    listener: TcpListener,
    state: Shared,
    limits: Limits,
    stop: Arc<AtomicBool>,
) -> std::io::Result<()> {
    let open = Arc::new(AtomicUsize::new(0));
    let fifo = Arc::new(Fifo::default());
    listener.set_nonblocking(true)?;
    let mut handles: Vec<std::thread::JoinHandle<()>> = Vec::new();
    while !stop.load(Ordering::SeqCst) {
        match listener.accept() {
            Ok((stream, _)) => {
                let _ = stream.set_nonblocking(false);
                if open.fetch_add(1, Ordering::SeqCst) >= limits.max_connections {
                    open.fetch_sub(1, Ordering::SeqCst);
                    let mut s = stream;
                    let _ = s.write_all(b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 5\r\nConnection: close\r\n\r\nbusy\n");
                    continue;
                }
                let (state, limits, open, stop, fifo) = (
                    state.clone(),
                    limits.clone(),
                    open.clone(),
                    stop.clone(),
                    fifo.clone(),
                );
                handles.retain(|h| !h.is_finished());
                handles.push(std::thread::spawn(move || {
                    connection(stream, &state, &limits, &stop, &fifo);
                    open.fetch_sub(1, Ordering::SeqCst);
                }));
            }
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                std::thread::sleep(Duration::from_millis(5))
            }
            Err(e) => eprintln!("mp-serve: accept: {e}"),
        }
    }
    // In-flight requests finish before the server returns.
    for h in handles {
        let _ = h.join();
    }
    Ok(())
}

/// One connection: `GET /healthz` answered as plain HTTP, anything else a
/// WebSocket handshake, then the metadata and a reply per request.
fn connection(stream: TcpStream, state: &Shared, limits: &Limits, stop: &AtomicBool, fifo: &Fifo) {
    let _ = stream.set_read_timeout(Some(limits.idle));
    let _ = stream.set_write_timeout(Some(limits.idle));
    let mut head = [0u8; 16];
    let seen = stream.peek(&mut head).unwrap_or(0);
    if head[..seen].starts_with(b"GET /healthz") {
        let mut s = stream;
        let mut buf = [0u8; 1024];
        let _ = s.read(&mut buf);
        let _ = s.write_all(b"HTTP/1.1 200 OK\r\nContent-Type: text/plain\r\nContent-Length: 3\r\nConnection: close\r\n\r\nok\n");
        return;
    }
    let config = tungstenite::protocol::WebSocketConfig::default()
        .max_message_size(Some(limits.max_message))
        .max_frame_size(Some(limits.max_message));
    let Ok(mut ws) = tungstenite::accept_with_config(stream, Some(config)) else {
        return;
    };
    let metadata = {
        let Ok(s) = state.read() else { return };
        msgpack::to_bytes(&s.metadata())
    };
    if ws.send(tungstenite::Message::binary(metadata)).is_err() {
        return;
    }
    // Reads wake every `TICK` to see whether the server is stopping; a
    // message half read stays buffered across them.
    let _ = ws.get_ref().set_read_timeout(Some(TICK.min(limits.idle)));
    let mut quiet = Duration::ZERO;
    // A connection is an episode: its instances, carried step to step.
    let mut episode = Episode::default();
    loop {
        let msg = match ws.read() {
            Ok(m) => {
                quiet = Duration::ZERO;
                m
            }
            Err(tungstenite::Error::Io(e))
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                ) =>
            {
                quiet += TICK;
                if stop.load(Ordering::SeqCst) || quiet >= limits.idle {
                    let _ = ws.close(None);
                    let _ = ws.flush();
                    return;
                }
                continue;
            }
            Err(tungstenite::Error::Capacity(e)) => {
                let _ = ws.send(tungstenite::Message::text(format!(
                    "refused: {e} (the limit is {} bytes)",
                    limits.max_message
                )));
                let _ = ws.close(None);
                return;
            }
            Err(_) => return,
        };
        let reply = match msg {
            tungstenite::Message::Binary(b) => {
                // The library as it is now; a reload does not touch it.
                let served = match state.read() {
                    Ok(s) => s.clone(),
                    Err(_) => return,
                };
                match fifo.run(limits.max_queue, || served.infer_in(&b, &mut episode)) {
                    Some(Ok(v)) => tungstenite::Message::binary(msgpack::to_bytes(&v)),
                    Some(Err(e)) => tungstenite::Message::text(e),
                    None => tungstenite::Message::text(format!(
                        "busy: {} requests are waiting; try again",
                        limits.max_queue
                    )),
                }
            }
            tungstenite::Message::Text(_) => {
                tungstenite::Message::text("a request is a binary msgpack message (see docs/serving.md)")
            }
            tungstenite::Message::Close(_) => return,
            _ => continue,
        };
        if ws.send(reply).is_err() {
            return;
        }
    }
}

/// A WebSocket client of [`serve`]: what `mp-serve replay` and the tests
/// use.
pub struct Client {
    ws: tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<TcpStream>>,
    pub metadata: Value,
}

impl Client {
    pub fn connect(url: &str) -> Result<Client, String> {
        let (mut ws, _) = tungstenite::connect(url).map_err(|e| format!("{url}: {e}"))?;
        let metadata = match ws.read().map_err(|e| format!("{url}: {e}"))? {
            tungstenite::Message::Binary(b) => msgpack::decode(&b)?,
            other => {
                return Err(format!(
                    "{url}: the server's first message is not its metadata: {other:?}"
                ));
            }
        };
        Ok(Client { ws, metadata })
    }

    /// One request; a server's refusal is `Err` with its reason.
    pub fn infer(&mut self, request: &Value) -> Result<Value, String> {
        self.send_raw(msgpack::to_bytes(request))
    }

    /// The first part of a message's bytes in one frame that never
    /// finishes, then the connection dropped: a client gone mid-request.
    pub fn send_partial(self, bytes: &[u8]) -> std::io::Result<()> {
        let mut s = match self.ws.into_inner() {
            tungstenite::stream::MaybeTlsStream::Plain(s) => s,
            _ => return Ok(()),
        };
        // A binary frame header claiming twice what follows (client frames
        // are masked; the mask is zero).
        let n = (bytes.len() * 2) as u64;
        let mut head = vec![0x82u8, 0x80 | 127];
        head.extend_from_slice(&n.to_be_bytes());
        head.extend_from_slice(&[0, 0, 0, 0]);
        s.write_all(&head)?;
        s.write_all(bytes)?;
        s.flush()
    }

    pub fn send_raw(&mut self, bytes: Vec<u8>) -> Result<Value, String> {
        self.ws
            .send(tungstenite::Message::binary(bytes))
            .map_err(|e| e.to_string())?;
        loop {
            match self.ws.read().map_err(|e| e.to_string())? {
                tungstenite::Message::Binary(b) => return msgpack::decode(&b),
                tungstenite::Message::Text(t) => return Err(t.to_string()),
                tungstenite::Message::Close(_) => return Err("the server closed the connection".into()),
                _ => continue,
            }
        }
    }
}

/// A step's request from its observed parts, as [`Served::infer`] reads it.
pub fn request(task: &str, step: u32, object: &PointCloud, placement: &PointCloud) -> Value {
    let mut m = vec![
        (Value::str("task"), Value::str(task)),
        (Value::str("step"), Value::UInt(step as u64)),
    ];
    for (part, c) in [("object", object), ("placement", placement)] {
        let n = c.points.len();
        let flat: Vec<f32> = c.points.iter().flatten().copied().collect();
        m.push((
            Value::str(format!("{part}_points")),
            NdArray::from_f32(vec![n, 3], &flat).to_value(),
        ));
        if let Some(cols) = &c.colors {
            let a = NdArray {
                dtype: "|u1".into(),
                shape: vec![n, 3],
                data: cols.iter().flatten().copied().collect(),
            };
            m.push((Value::str(format!("{part}_colors")), a.to_value()));
        }
        if let Some(nm) = &c.normals {
            let flat: Vec<f32> = nm.iter().flatten().copied().collect();
            m.push((
                Value::str(format!("{part}_normals")),
                NdArray::from_f32(vec![n, 3], &flat).to_value(),
            ));
        }
    }
    Value::Map(m)
}

/// The reply's pose for a phase, if it has one: its translation, and its
/// rotation from the quaternion the reply carries.
pub fn reply_pose(reply: &Value, phase: Phase) -> Option<Pose> {
    camera::pose_of(reply, &phase.to_string(), "the reply")
        .ok()
        .flatten()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Requests run one at a time in arrival order, and a full queue
    /// refuses at once rather than after the requests ahead.
    #[test]
    fn the_queue_serves_in_arrival_order_and_refuses_when_full() {
        let q = Arc::new(Fifo::default());
        let order = Arc::new(std::sync::Mutex::new(Vec::new()));
        let (go, wait) = std::sync::mpsc::channel::<()>();
        let first = {
            let q = q.clone();
            std::thread::spawn(move || {
                q.run(8, || {
                    let _ = wait.recv();
                })
            })
        };
        std::thread::sleep(Duration::from_millis(50));
        let later: Vec<_> = (1..=3)
            .map(|i| {
                let (q, order) = (q.clone(), order.clone());
                let h = std::thread::spawn(move || q.run(8, || order.lock().unwrap().push(i)));
                std::thread::sleep(Duration::from_millis(30));
                h
            })
            .collect();
        let t = Instant::now();
        assert!(q.run(2, || ()).is_none(), "four ahead of a limit of two");
        assert!(
            t.elapsed() < Duration::from_millis(100),
            "refused without waiting"
        );
        go.send(()).unwrap();
        assert!(first.join().unwrap().is_some());
        for h in later {
            assert!(h.join().unwrap().is_some());
        }
        assert_eq!(*order.lock().unwrap(), vec![1, 2, 3]);
    }
}
