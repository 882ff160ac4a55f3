//! The live head sets and how each is replaced: a server serves one or more named head sets
//! (a policy's heads each) on its one frozen backbone; loads run on a background thread, are
//! validated (every docs/model.md check plus a warm-up step), and switch one head set in
//! atomically between two requests while the others keep serving. Only heads load.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{mpsc, Arc, Mutex};

use arc_swap::ArcSwap;
use lmoe_client::monotonic_ns;
use lmoe_model::engine::WarmupFeatures;
use lmoe_model::{Engine, Policy};
use lmoe_schema::{LoadRecord, Pod, Status, MAX_HISTORY};

use super::Refusal;

/// A checkpoint that serves: its head set's name, its heads, version and where it came from.
pub struct Live {
    /// The head set it serves as (`lmoe serve --checkpoint NAME=FILE`).
    pub heads: String,
    pub policy: Policy,
    /// The same heads in differentiable mode, for RTC's guidance form (`--rtc-guidance`).
    pub guide: Option<Policy>,
    /// Monotonic per server, from 1.
    pub version: u64,
    pub hash: u64,
    pub source: String,
}

/// What a finished load reports to the server loop.
#[derive(Debug)]
pub struct LoadDone {
    pub ticket: u64,
    /// The head set it was for.
    pub heads: String,
    /// The version it went live as, or why it did not.
    pub outcome: Result<u64, Refusal>,
}

/// A head set to serve from the start: its name, heads, and (with `--rtc-guidance`) the
/// same heads in differentiable mode.
pub struct HeadSet {
    pub name: String,
    pub policy: Policy,
    pub guide: Option<Policy>,
}

/// The live head sets (the default first), the load history and the loader.
pub struct Models {
    pub engine: Arc<Engine>,
    /// Each head set's live checkpoint (which names it), swapped on its own; the default first.
    slots: Vec<Arc<ArcSwap<Live>>>,
    history: Arc<Mutex<VecDeque<LoadRecord>>>,
    next_version: Arc<AtomicU64>,
    next_ticket: u64,
    loading: Option<u64>,
    warmup: Arc<WarmupFeatures>,
    allow_dir: Option<PathBuf>,
    done_tx: mpsc::Sender<LoadDone>,
    done_rx: mpsc::Receiver<LoadDone>,
    /// Called by the loader thread when a load ends (wakes the server loop).
    on_done: Arc<dyn Fn() + Send + Sync>,
    /// Tests only: how long a load waits between opening the file and reading it.
    pub load_pause: std::time::Duration,
    /// The heads' arithmetic (`--heads-precision`): every checkpoint swapped in runs at it.
    pub heads_precision: lmoe_model::Precision,
    /// The loader's CPUs (`--compute-cpus`) and the process's, when placed.
    pub loader_cpus: Option<(crate::placement::CpuList, crate::placement::CpuList)>,
    /// RTC's guidance clip when every checkpoint also loads in differentiable mode.
    guidance: Option<f32>,
}

fn record(ticket: u64, source: &str, heads: &str) -> LoadRecord {
    let mut r = LoadRecord::zeroed();
    r.ticket = ticket;
    r.requested_ns = monotonic_ns();
    r.status = Status::Accepted.code();
    r.set_source(source);
    r.set_heads(heads);
    r
}

fn update(history: &Mutex<VecDeque<LoadRecord>>, ticket: u64, f: impl FnOnce(&mut LoadRecord)) {
    let mut h = history.lock().unwrap_or_else(|p| p.into_inner());
    if let Some(r) = h.iter_mut().find(|r| r.ticket == ticket) {
        f(r);
    }
}

impl Models {
    /// Start serving `sets` (the first is the default), versions 1, 2, ... in their order.
    /// `guidance`: RTC's guidance clip, when every set comes with its differentiable heads
    /// (every later swap then loads them too).
    pub fn new(
        engine: Arc<Engine>,
        sets: Vec<HeadSet>,
        guidance: Option<f32>,
        allow_dir: Option<PathBuf>,
        on_done: Arc<dyn Fn() + Send + Sync>,
    ) -> anyhow::Result<Self> {
        let warmup = Arc::new(engine.warmup_features()?);
        let (mut slots, mut history) = (Vec::new(), VecDeque::new());
        for (i, set) in sets.into_iter().enumerate() {
            let HeadSet { name, policy, guide } = set;
            fits_wire(&policy.config).map_err(|e| anyhow::anyhow!("{}: {e}", policy.source))?;
            engine.warm_up(&policy, &warmup)?;
            if guidance.is_some() != guide.is_some() {
                anyhow::bail!("head set '{name}': the differentiable heads go with --rtc-guidance");
            }
            if let Some(g) = &guide {
                check_guide(&policy, g).map_err(|r| anyhow::anyhow!(r.message))?;
            }
            let (version, source) = (i as u64 + 1, policy.source.to_string());
            let mut rec = record(version, &source, &name);
            rec.version = version;
            rec.hash = policy.content_hash;
            rec.status = Status::Ok.code();
            rec.finished_ns = monotonic_ns();
            rec.set_reason("start-up checkpoint");
            history.push_back(rec);
            let live = Live { heads: name, hash: policy.content_hash, policy, guide, version, source };
            slots.push(Arc::new(ArcSwap::from_pointee(live)));
        }
        if slots.is_empty() || slots.len() > lmoe_schema::MAX_HEAD_SETS {
            anyhow::bail!("{} head sets; a server serves 1 to {}", slots.len(), lmoe_schema::MAX_HEAD_SETS);
        }
        while history.len() > MAX_HISTORY {
            history.pop_front();
        }
        let next = slots.len() as u64 + 1;
        let (done_tx, done_rx) = mpsc::channel();
        let allow_dir = match allow_dir {
            Some(d) => Some(d.canonicalize().map_err(|e| anyhow::anyhow!("--checkpoint-dir {}: {e}", d.display()))?),
            None => None,
        };
        Ok(Self {
            engine,
            slots,
            history: Arc::new(Mutex::new(history)),
            next_version: Arc::new(AtomicU64::new(next)),
            next_ticket: next,
            loading: None,
            warmup,
            allow_dir,
            done_tx,
            done_rx,
            on_done,
            load_pause: std::time::Duration::ZERO,
            heads_precision: lmoe_model::Precision::F32,
            loader_cpus: None,
            guidance,
        })
    }

    /// How RTC requests are answered: guidance when the differentiable heads are loaded.
    pub fn rtc_form(&self) -> lmoe_model::RtcForm {
        self.guidance.map_or(lmoe_model::RtcForm::Inpaint, |beta| lmoe_model::RtcForm::Guidance { beta })
    }

    /// The default head set's checkpoint for the next request (an in-flight request keeps
    /// its own).
    pub fn live(&self) -> Arc<Live> {
        self.slots[0].load_full()
    }

    /// Every head set's live checkpoint, the default first.
    pub fn all_live(&self) -> Vec<Arc<Live>> {
        self.slots.iter().map(|s| s.load_full()).collect()
    }

    fn slot(&self, heads: &str) -> Result<&Arc<ArcSwap<Live>>, Refusal> {
        if heads.is_empty() {
            return Ok(&self.slots[0]);
        }
        self.slots.iter().find(|s| s.load().heads == heads).ok_or_else(|| {
            let served: Vec<String> = self.slots.iter().map(|s| s.load().heads.clone()).collect();
            Refusal::new(
                Status::BadRequest,
                format!("no head set is called '{heads}' (this server serves {})", served.join(", ")),
            )
        })
    }

    /// The checkpoint of the head set `heads` names (`""`: the default one), or a
    /// `bad_request` naming the head sets served.
    pub fn live_named(&self, heads: &str) -> Result<Arc<Live>, Refusal> {
        Ok(self.slot(heads)?.load_full())
    }

    /// Load records, oldest first.
    pub fn history(&self) -> Vec<LoadRecord> {
        self.history.lock().unwrap_or_else(|p| p.into_inner()).iter().copied().collect()
    }

    pub fn is_loading(&self) -> bool {
        self.loading.is_some()
    }

    /// Finished loads since the last call.
    pub fn finished(&mut self) -> Vec<LoadDone> {
        let done: Vec<_> = self.done_rx.try_iter().collect();
        if done.iter().any(|d| Some(d.ticket) == self.loading) {
            self.loading = None;
        }
        done
    }

    /// Resolve a requested path against the allow-directory, if one is set.
    fn resolve(&self, path: &str) -> Result<PathBuf, Refusal> {
        let p = Path::new(path);
        let Some(dir) = &self.allow_dir else {
            return Ok(p.to_path_buf());
        };
        let p = if p.is_relative() { dir.join(p) } else { p.to_path_buf() };
        let outside = || {
            Refusal::new(Status::PathNotAllowed, format!("{path}: outside the checkpoint directory {}", dir.display()))
        };
        // Resolve symlinks and `..`: of the file when it exists, else of its parent.
        let resolved = match p.canonicalize() {
            Ok(c) => c,
            Err(_) => {
                let parent = p.parent().and_then(|q| q.canonicalize().ok()).ok_or_else(outside)?;
                parent.join(p.file_name().ok_or_else(outside)?)
            }
        };
        if resolved.starts_with(dir) {
            Ok(resolved)
        } else {
            Err(outside())
        }
    }

    /// Start loading `path` for the head set `heads` (`""`: the default one) on a background
    /// thread. Returns the ticket, or why not.
    pub fn start_swap(&mut self, heads: &str, path: &str) -> Result<u64, Refusal> {
        if let Some(t) = self.loading {
            return Err(Refusal::new(Status::SwapBusy, format!("load {t} is still running")));
        }
        let live = self.slot(heads)?.clone();
        let name = live.load().heads.clone();
        let ticket = self.next_ticket;
        self.next_ticket += 1;
        let resolved = self.resolve(path);
        {
            let mut h = self.history.lock().unwrap_or_else(|p| p.into_inner());
            h.push_back(record(ticket, path, &name));
            while h.len() > MAX_HISTORY {
                h.pop_front();
            }
        }
        let resolved = match resolved {
            Ok(p) => p,
            Err(refused) => {
                update(&self.history, ticket, |r| {
                    r.status = refused.status.code();
                    r.finished_ns = monotonic_ns();
                    r.set_reason(&refused.message);
                });
                return Err(refused);
            }
        };
        self.loading = Some(ticket);
        let (engine, warmup, history) = (self.engine.clone(), self.warmup.clone(), self.history.clone());
        let (next_version, tx, on_done) = (self.next_version.clone(), self.done_tx.clone(), self.on_done.clone());
        let how = LoadHow { pause: self.load_pause, guided: self.guidance.is_some(), precision: self.heads_precision };
        let loader_cpus = self.loader_cpus.clone();
        let spawned = std::thread::Builder::new().name(format!("load-{ticket}")).spawn(move || {
            lower_this_threads_priority(loader_cpus.as_ref());
            let outcome = load_and_switch(&engine, &warmup, (&live, &name), &next_version, &resolved, how);
            update(&history, ticket, |r| {
                r.finished_ns = monotonic_ns();
                match &outcome {
                    Ok((v, hash)) => {
                        r.status = Status::Ok.code();
                        r.version = *v;
                        r.hash = *hash;
                        r.set_reason("live");
                    }
                    Err(refused) => {
                        r.status = refused.status.code();
                        r.set_reason(&refused.message);
                    }
                }
            });
            let _ = tx.send(LoadDone { ticket, heads: name, outcome: outcome.map(|(v, _)| v) });
            on_done();
        });
        if let Err(e) = spawned {
            self.loading = None;
            return Err(Refusal::new(Status::Internal, format!("starting the loader thread: {e}")));
        }
        Ok(ticket)
    }
}

/// Run the loader at SCHED_OTHER nice 10 (leaving the control thread's SCHED_FIFO, which it
/// inherits) on the compute CPUs, so that reading, hashing and checking a checkpoint yields
/// the CPU to the inference thread and never to a driver's loop.
fn lower_this_threads_priority(cpus: Option<&(crate::placement::CpuList, crate::placement::CpuList)>) {
    let nice = crate::placement::current_nice().max(10);
    let placed = crate::placement::set_priority(crate::placement::Priority::Nice(nice), "the loader")
        .and_then(|()| cpus.map_or(Ok(()), |(c, allowed)| crate::placement::set_affinity(c, allowed, "the loader")));
    if let Err(e) = placed {
        tracing::warn!(error = %e, "the loader keeps its inherited placement");
    }
}

/// Whether a policy's outputs fit the wire's bounds (lmoe-schema), so it can serve.
pub fn fits_wire(c: &lmoe_model::PolicyConfig) -> Result<(), String> {
    use lmoe_schema::{MAX_ACTION_DIM, MAX_DDIM_STEPS, MAX_EXPERTS, MAX_HORIZON, MAX_PROPRIO};
    for (field, v, max) in [
        ("horizon", c.horizon, MAX_HORIZON),
        ("action_dim", c.action_dim, MAX_ACTION_DIM),
        ("proprio_dim", c.proprio_dim, MAX_PROPRIO),
        ("moe.experts", c.moe.experts, MAX_EXPERTS),
        ("diffusion.inference_steps", c.diffusion.inference_steps, MAX_DDIM_STEPS),
    ] {
        if v > max {
            return Err(format!("config field '{field}': {v} is over the wire bound {max}"));
        }
    }
    Ok(())
}

/// How a swap loads: the test pause, whether the differentiable copy loads too, and the heads'
/// arithmetic.
#[derive(Clone, Copy)]
struct LoadHow {
    pause: std::time::Duration,
    guided: bool,
    precision: lmoe_model::Precision,
}

/// Load, validate, convert to the server's heads precision, warm up; then switch. Returns
/// (version, hash).
fn load_and_switch(
    engine: &Engine,
    warmup: &WarmupFeatures,
    (live, heads): (&ArcSwap<Live>, &str),
    next_version: &AtomicU64,
    path: &Path,
    LoadHow { pause, guided, precision }: LoadHow,
) -> Result<(u64, u64), Refusal> {
    let backbone = engine.backbone();
    let bad = |e: &dyn std::fmt::Display| Refusal::new(Status::BadCheckpoint, e.to_string());
    let wf = lmoe_model::weights::WeightFile::open(path).map_err(|e| bad(&e))?;
    std::thread::sleep(pause);
    let (block, tokens) = (backbone.config.block(), backbone.tokenizer.max_tokens());
    let mut policy = Policy::load_opened(wf, path, &block, tokens, engine.device()).map_err(|e| bad(&e))?;
    fits_wire(&policy.config).map_err(|e| Refusal::new(Status::BadCheckpoint, e))?;
    policy.set_heads_precision(precision).map_err(|e| bad(&format!("--heads-precision: {e}")))?;
    crate::models::warn_other_backbone(&policy, backbone);
    engine.warm_up(&policy, warmup).map_err(|e| bad(&format!("warm-up step: {e}")))?;
    // RTC's guidance form: the same file again, in differentiable mode.
    let guide = match guided {
        true => {
            let target = lmoe_model::Target::new(engine.device(), lmoe_model::Mode::Differentiable);
            let g =
                Policy::load(path, &block, tokens, target).map_err(|e| bad(&format!("differentiable copy: {e}")))?;
            check_guide(&policy, &g)?;
            Some(g)
        }
        false => None,
    };
    let version = next_version.fetch_add(1, Ordering::SeqCst);
    let hash = policy.content_hash;
    let source = policy.source.to_string();
    live.store(Arc::new(Live { heads: heads.to_string(), policy, guide, version, hash, source }));
    Ok((version, hash))
}

/// The differentiable copy must hold the same tensors (a file replaced between the two reads
/// gives another content hash).
fn check_guide(policy: &Policy, guide: &Policy) -> Result<(), Refusal> {
    if guide.content_hash == policy.content_hash {
        return Ok(());
    }
    Err(Refusal::new(
        Status::BadCheckpoint,
        format!(
            "the differentiable copy (content {:016x}) is not the checkpoint's ({:016x}): the file changed while loading",
            guide.content_hash, policy.content_hash
        ),
    ))
}
