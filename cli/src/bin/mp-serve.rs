//! `mp-serve`: the policy served to a live robot over a WebSocket.

use std::net::TcpListener;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, RwLock};
use std::time::Duration;

use anyhow::Context;
use clap::{Parser, Subcommand};
use mp_cli::serve::replay::{replay, step_requests};
use mp_cli::serve::{Client, Limits, Served, load, serve, stamp};
use mp_infer::policy::PolicyConfig;
use mp_ingest::Profile;

/// Serves the Match Policy from a library held in memory: a WebSocket in
/// openpi's convention (msgpack, numpy arrays as openpi's msgpack_numpy
/// packs them, the server's metadata first), so that
/// `matchpolicy.serve.Client(url).infer(obs)` or openpi's own
/// `WebsocketClientPolicy` get a step's pick, preplace and place TCP
/// poses from the step's segmented object and placement clouds.
/// `GET /healthz` answers on the same port. Protocol: docs/serving.md.
///
/// Examples:
///   mp-serve --library mp-library                 (ws://127.0.0.1:8000)
///   mp-serve --library mp-library --watch         (reloads when it changes)
///   mp-serve replay test/*.mcap --url ws://127.0.0.1:8000 --csv replay.csv
#[derive(Parser)]
#[command(version, verbatim_doc_comment, args_conflicts_with_subcommands = true)]
struct Args {
    #[command(subcommand)]
    command: Option<Command>,
    #[arg(long, env = "MP_LIBRARY", default_value = "mp-library")]
    library: PathBuf,
    #[arg(long, default_value = "127.0.0.1:8000")]
    bind: String,
    /// Reload the library when its files change (checked every 2 s). The
    /// new one is swapped in whole; requests in flight finish on the old
    /// one, and a library that does not read is refused while the old one
    /// keeps serving.
    #[arg(long)]
    watch: bool,
    /// Connections served at once; more are answered 503.
    #[arg(long, default_value_t = 64)]
    max_connections: usize,
    /// Largest request, MiB; a larger one closes its connection unread.
    #[arg(long, default_value_t = 64)]
    max_request_mib: usize,
    /// Requests waiting for their turn (they run one at a time, each on
    /// every core); one more is answered "busy".
    #[arg(long, default_value_t = 32)]
    max_queue: usize,
    /// Seconds a client may stay silent, mid-request or between requests.
    #[arg(long, default_value_t = 60)]
    idle_seconds: u64,
    /// RANSAC seeds per demo (as mp-infer's).
    #[arg(long, default_value_t = 5)]
    seeds: u64,
}

#[derive(Subcommand)]
enum Command {
    /// Streams recorded sessions to a server step by step, at the
    /// keyframes' observations, as a robot would, and writes the replies
    /// in `mp-infer --csv`'s columns.
    Replay {
        /// Sessions (MCAP files or rosbag2 directories).
        #[arg(required = true)]
        sessions: Vec<PathBuf>,
        #[arg(long, default_value = "ws://127.0.0.1:8000")]
        url: String,
        #[arg(long)]
        csv: PathBuf,
        /// Send each step's camera images (colour, depth, mask, K, pose,
        /// labels: the camera form) instead of its segmented clouds.
        #[arg(long)]
        cameras: bool,
    },
    /// A load generator: the sessions' step requests (the replay's) sent by
    /// 1, 4 and 16 clients at once (`--clients`), each on its own
    /// connection, back to back; prints p50, p95 and p99 latency and
    /// requests per second per concurrency. With `--fault-every N`, every
    /// Nth request is replaced by a fault (malformed msgpack, a wrong shape,
    /// a NaN, an oversized message, a client that hangs up mid-request),
    /// and the faults and their replies are counted: a soak test.
    Load {
        #[arg(required = true)]
        sessions: Vec<PathBuf>,
        #[arg(long, default_value = "ws://127.0.0.1:8000")]
        url: String,
        #[arg(long, value_delimiter = ',', default_value = "1,4,16")]
        clients: Vec<usize>,
        /// Requests per concurrency.
        #[arg(long, default_value_t = 40)]
        requests: usize,
        #[arg(long)]
        fault_every: Option<usize>,
        /// The server's process id, for its peak resident memory.
        #[arg(long)]
        server_pid: Option<u32>,
        /// Send the camera form (as `replay --cameras`).
        #[arg(long)]
        cameras: bool,
    },
}

fn main() -> ExitCode {
    let args = Args::parse();
    let result = match &args.command {
        Some(Command::Replay {
            sessions,
            url,
            csv,
            cameras,
        }) => run_replay(sessions, url, csv, *cameras),
        Some(Command::Load {
            sessions,
            url,
            clients,
            requests,
            fault_every,
            server_pid,
            cameras,
        }) => run_load(
            sessions,
            url,
            clients,
            *requests,
            *fault_every,
            *server_pid,
            *cameras,
        ),
        None => run_server(&args),
    };
    match result {
        Ok(true) => ExitCode::SUCCESS,
        Ok(false) => ExitCode::FAILURE,
        Err(e) => {
            eprintln!("mp-serve: error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run_server(args: &Args) -> anyhow::Result<bool> {
    let cfg = PolicyConfig {
        seeds: args.seeds,
        ..PolicyConfig::default()
    };
    let served = Served::load(&args.library, &cfg).map_err(anyhow::Error::msg)?;
    let keys = served.bank.by_key.len();
    let state = Arc::new(RwLock::new(Arc::new(served)));
    let listener = TcpListener::bind(&args.bind).with_context(|| format!("binding {}", args.bind))?;
    eprintln!(
        "mp-serve: {} ({keys} keys) on ws://{}",
        args.library.display(),
        listener.local_addr().map(|a| a.to_string()).unwrap_or_default()
    );
    // SIGTERM or SIGINT: stop accepting, let requests in flight finish,
    // exit. SIGHUP: reload now (as --watch does when files change).
    let stop = Arc::new(AtomicBool::new(false));
    let hup = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGTERM, signal_hook::consts::SIGINT] {
        signal_hook::flag::register(sig, stop.clone()).context("installing the signal handlers")?;
    }
    signal_hook::flag::register(signal_hook::consts::SIGHUP, hup.clone())
        .context("installing the signal handlers")?;
    {
        let (state, library, cfg, stop, hup, watch) = (
            state.clone(),
            args.library.clone(),
            cfg.clone(),
            stop.clone(),
            hup.clone(),
            args.watch,
        );
        std::thread::spawn(move || {
            // A damaged library is tried again only once its files change.
            let mut seen = state.read().map(|s| s.stamp.clone()).unwrap_or_default();
            let mut since = std::time::Instant::now();
            while !stop.load(Ordering::SeqCst) {
                std::thread::sleep(Duration::from_millis(100));
                let asked = hup.swap(false, Ordering::SeqCst);
                let due = watch && since.elapsed() >= Duration::from_secs(2);
                if !(asked || due) {
                    continue;
                }
                since = std::time::Instant::now();
                let now = stamp(&library);
                if now == seen && !asked {
                    continue;
                }
                seen = now;
                match Served::load(&library, &cfg) {
                    Ok(new) => {
                        if let Ok(mut s) = state.write() {
                            *s = Arc::new(new);
                            eprintln!("mp-serve: reloaded {}", library.display());
                        }
                    }
                    Err(e) => eprintln!("mp-serve: not reloaded, still serving the previous library: {e}"),
                }
            }
        });
    }
    let limits = Limits {
        max_message: args.max_request_mib << 20,
        max_connections: args.max_connections,
        idle: Duration::from_secs(args.idle_seconds),
        max_queue: args.max_queue,
    };
    serve(listener, state, limits, stop)?;
    eprintln!("mp-serve: stopped (requests in flight were answered)");
    Ok(true)
}

fn run_replay(sessions: &[PathBuf], url: &str, csv: &std::path::Path, cameras: bool) -> anyhow::Result<bool> {
    let mut client = Client::connect(url).map_err(anyhow::Error::msg)?;
    let voxel = PolicyConfig::default().registration.voxel;
    let mut rows = Vec::new();
    let mut ok = true;
    for path in mp_ingest::session::expand_inputs(sessions) {
        let r = Profile::for_recording(None, &path)
            .map_err(|e| e.to_string())
            .and_then(|(profile, _)| replay(&path, &profile, &mut client, voxel, cameras));
        match r {
            Ok(r) => rows.extend(r),
            Err(e) => {
                eprintln!("{}: error: {e}", path.display());
                ok = false;
            }
        }
    }
    mp_cli::write_csv(csv, &rows).with_context(|| format!("writing {}", csv.display()))?;
    Ok(ok)
}

fn run_load(
    sessions: &[PathBuf],
    url: &str,
    clients: &[usize],
    requests: usize,
    fault_every: Option<usize>,
    server_pid: Option<u32>,
    cameras: bool,
) -> anyhow::Result<bool> {
    let client = Client::connect(url).map_err(anyhow::Error::msg)?;
    let voxel = PolicyConfig::default().registration.voxel;
    let mut pool = Vec::new();
    for path in mp_ingest::session::expand_inputs(sessions) {
        let r = Profile::for_recording(None, &path)
            .map_err(|e| e.to_string())
            .and_then(|(profile, _)| step_requests(&path, &profile, &client.metadata, voxel, cameras));
        match r {
            Ok(r) => pool.extend(r.steps.into_iter().filter_map(|s| s.3.ok())),
            Err(e) => eprintln!("{}: error: {e}", path.display()),
        }
    }
    drop(client);
    println!(
        "{} requests from {} sessions, {requests} per concurrency",
        pool.len(),
        sessions.len()
    );
    println!("| clients | served | refused | failed | p50 ms | p95 ms | p99 ms | req/s |");
    println!("|---|---|---|---|---|---|---|---|");
    let mut ok = true;
    let mut faults: Vec<(&str, usize, usize)> = Vec::new();
    for &c in clients {
        let r = load::run(url, &pool, c, requests, fault_every).map_err(anyhow::Error::msg)?;
        println!(
            "| {c} | {} | {} | {} | {:.0} | {:.0} | {:.0} | {:.2} |",
            r.served,
            r.refused,
            r.failed,
            r.percentile(0.5) * 1e3,
            r.percentile(0.95) * 1e3,
            r.percentile(0.99) * 1e3,
            r.rps()
        );
        ok &= r.failed == 0;
        for f in r.faults {
            match faults.iter_mut().find(|g| g.0 == f.0) {
                Some(g) => {
                    g.1 += f.1;
                    g.2 += f.2;
                }
                None => faults.push(f),
            }
        }
    }
    if fault_every.is_some() {
        for (kind, sent, answered) in &faults {
            println!("fault {kind}: {sent} sent, {answered} answered as they should be");
            ok &= sent == answered;
        }
    }
    if let Some(kb) = server_pid.and_then(load::peak_rss_kb) {
        println!("server peak resident memory: {:.0} MiB", kb as f64 / 1024.0);
    }
    Ok(ok)
}
