//! Where threads run and at which priority: CPU affinity, SCHED_OTHER nice levels,
//! SCHED_BATCH, SCHED_IDLE and SCHED_FIFO, and memory locking, so that lmoe can share a
//! machine with a robot's real-time driver. Every refusal names the permission that is
//! missing and the fix; what each thread got is read back from /proc.

use std::fmt;
use std::str::FromStr;

use anyhow::{bail, Result};

/// A CPU list as `taskset -c` and systemd's `AllowedCPUs=` write it: `0,2-3`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CpuList(pub Vec<usize>);

impl FromStr for CpuList {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        let mut cpus = Vec::new();
        for part in s.split(',').map(str::trim) {
            let (a, b) = part.split_once('-').unwrap_or((part, part));
            let parse = |x: &str| x.trim().parse::<usize>().map_err(|_| format!("'{s}': want CPUs like 0,2-3"));
            let (a, b) = (parse(a)?, parse(b)?);
            if a > b || b >= libc::CPU_SETSIZE as usize {
                return Err(format!("'{s}': range {a}-{b} is empty or past CPU {}", libc::CPU_SETSIZE - 1));
            }
            cpus.extend(a..=b);
        }
        cpus.sort_unstable();
        cpus.dedup();
        Ok(Self(cpus))
    }
}

impl fmt::Display for CpuList {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut out: Vec<String> = Vec::new();
        let mut i = 0;
        while i < self.0.len() {
            let mut j = i;
            while j + 1 < self.0.len() && self.0[j + 1] == self.0[j] + 1 {
                j += 1;
            }
            out.push(if i == j { self.0[i].to_string() } else { format!("{}-{}", self.0[i], self.0[j]) });
            i = j + 1;
        }
        f.write_str(&out.join(","))
    }
}

/// The scheduling class of threads that must not disturb a driver.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Priority {
    /// SCHED_OTHER at nice 0 (what they inherit otherwise).
    Normal,
    /// SCHED_OTHER at this nice level (-20..=19; below 0 needs CAP_SYS_NICE).
    Nice(i32),
    /// SCHED_BATCH: CPU-bound, woken later than interactive threads.
    Batch,
    /// SCHED_IDLE: runs only when no other thread of any priority wants the CPU.
    Idle,
}

impl FromStr for Priority {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "normal" => Ok(Self::Normal),
            "batch" => Ok(Self::Batch),
            "idle" => Ok(Self::Idle),
            _ => match s.strip_prefix("nice:").map(str::parse::<i32>) {
                Some(Ok(n)) if (-20..=19).contains(&n) => Ok(Self::Nice(n)),
                _ => Err(format!("'{s}': want normal, nice:N (N from -20 to 19), batch or idle")),
            },
        }
    }
}

impl fmt::Display for Priority {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Normal => f.write_str("normal"),
            Self::Nice(n) => write!(f, "nice:{n}"),
            Self::Batch => f.write_str("batch"),
            Self::Idle => f.write_str("idle"),
        }
    }
}

fn tid() -> libc::pid_t {
    // SAFETY: gettid has no preconditions.
    unsafe { libc::syscall(libc::SYS_gettid) as libc::pid_t }
}

fn errno() -> std::io::Error {
    std::io::Error::last_os_error()
}

/// The CPUs this process may use (its cpuset and affinity at start).
pub fn allowed_cpus() -> CpuList {
    // SAFETY: a zeroed cpu_set_t is a valid empty set; sched_getaffinity writes at most its size.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    // SAFETY: pid 0 is this thread; the pointer and size describe `set`.
    let r = unsafe { libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) };
    if r != 0 {
        return CpuList(vec![]);
    }
    // SAFETY: CPU_ISSET reads the set within CPU_SETSIZE.
    CpuList((0..libc::CPU_SETSIZE as usize).filter(|&c| unsafe { libc::CPU_ISSET(c, &set) }).collect())
}

/// Refuse `cpus` unless every one is in `allowed`; `flag` names the option.
fn check_cpuset(cpus: &CpuList, allowed: &CpuList, flag: &str) -> Result<()> {
    if let Some(c) = cpus.0.iter().find(|c| !allowed.0.contains(c)) {
        bail!(
            "{flag} {cpus}: CPU {c} is not in this process's cpuset (allowed: {allowed}); pick CPUs from \
             `taskset -pc $$`, or widen the unit's AllowedCPUs="
        );
    }
    Ok(())
}

/// Pin the calling thread to `cpus`, which must be in `allowed` (the process's CPUs at
/// start); `flag` names the option in the refusal.
pub fn set_affinity(cpus: &CpuList, allowed: &CpuList, flag: &str) -> Result<()> {
    set_affinity_of(0, cpus, allowed, flag)
}

/// [`set_affinity`] for thread `tid` of this process (0: the calling thread).
pub fn set_affinity_of(tid: libc::pid_t, cpus: &CpuList, allowed: &CpuList, flag: &str) -> Result<()> {
    check_cpuset(cpus, allowed, flag)?;
    // SAFETY: a zeroed cpu_set_t is an empty set; CPU_SET writes bits below CPU_SETSIZE
    // (CpuList's parser bounds every entry).
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &c in &cpus.0 {
        // SAFETY: see above.
        unsafe { libc::CPU_SET(c, &mut set) };
    }
    // SAFETY: a thread id (0: this thread); the pointer and size describe `set`.
    if unsafe { libc::sched_setaffinity(tid, std::mem::size_of::<libc::cpu_set_t>(), &set) } != 0 {
        bail!("{flag} {cpus}: sched_setaffinity failed: {}", errno());
    }
    Ok(())
}

/// The calling thread's nice level.
pub fn current_nice() -> i32 {
    nice_of(tid())
}

fn nice_of(t: libc::pid_t) -> i32 {
    // SAFETY: getpriority on a thread id; no memory is passed (-1 is also a valid level, so
    // an error reads as -1: harmless for the callers' "at least" use).
    unsafe { libc::getpriority(libc::PRIO_PROCESS, t as libc::id_t) }
}

/// Give the calling thread `p`, leaving SCHED_FIFO if it had inherited it. `Normal` keeps
/// the nice level the process was started with (under `nice 10`, say), so that it never
/// asks for a privilege.
pub fn set_priority(p: Priority, flag: &str) -> Result<()> {
    set_priority_of(tid(), p, flag)
}

/// [`set_priority`] for thread `t` of this process (0: the calling thread).
pub fn set_priority_of(t: libc::pid_t, p: Priority, flag: &str) -> Result<()> {
    // One id for the scheduler, the nice level read back and the one set.
    let t = if t == 0 { tid() } else { t };
    let (policy, nice) = match p {
        Priority::Normal => (libc::SCHED_OTHER, nice_of(t)),
        Priority::Nice(n) => (libc::SCHED_OTHER, n),
        Priority::Batch => (libc::SCHED_BATCH, 0),
        Priority::Idle => (libc::SCHED_IDLE, 0),
    };
    let param = libc::sched_param { sched_priority: 0 };
    // SAFETY: a thread id of this process and a valid sched_param.
    if unsafe { libc::sched_setscheduler(t, policy, &param) } != 0 {
        bail!("{flag} {p}: sched_setscheduler failed: {}", errno());
    }
    if policy != libc::SCHED_IDLE && nice != nice_of(t) {
        // SAFETY: setpriority on a thread id; no memory is passed.
        if unsafe { libc::setpriority(libc::PRIO_PROCESS, t as libc::id_t, nice) } != 0 {
            let e = errno();
            if e.raw_os_error() == Some(libc::EACCES) || e.raw_os_error() == Some(libc::EPERM) {
                bail!(
                    "{flag} {p}: a nice level below the current one needs CAP_SYS_NICE or RLIMIT_NICE >= {} \
                     (now {}); run with the capability (AmbientCapabilities=CAP_SYS_NICE, or LimitNICE= in the unit) \
                     or pick nice:0 and above",
                    20 - nice,
                    rlimit(libc::RLIMIT_NICE)
                );
            }
            bail!("{flag} {p}: setpriority failed: {e}");
        }
    }
    Ok(())
}

fn rlimit(which: libc::__rlimit_resource_t) -> String {
    let mut r = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit writes one rlimit.
    if unsafe { libc::getrlimit(which, &mut r) } != 0 {
        return "unknown".into();
    }
    if r.rlim_cur == libc::RLIM_INFINITY {
        "unlimited".into()
    } else {
        r.rlim_cur.to_string()
    }
}

/// Make the calling thread SCHED_FIFO at `prio` (1..=99).
pub fn set_fifo(prio: i32, flag: &str) -> Result<()> {
    if !(1..=99).contains(&prio) {
        bail!("{flag} {prio}: SCHED_FIFO priorities are 1 to 99");
    }
    let param = libc::sched_param { sched_priority: prio };
    // SAFETY: this thread's id and a valid sched_param.
    if unsafe { libc::sched_setscheduler(tid(), libc::SCHED_FIFO, &param) } != 0 {
        let e = errno();
        if e.raw_os_error() == Some(libc::EPERM) {
            bail!(
                "{flag} {prio}: SCHED_FIFO needs CAP_SYS_NICE or RLIMIT_RTPRIO >= {prio} (now {}); set LimitRTPRIO={prio} \
                 in the systemd unit (or `ulimit -r {prio}`, or /etc/security/limits.conf rtprio), or run with CAP_SYS_NICE",
                rlimit(libc::RLIMIT_RTPRIO)
            );
        }
        bail!("{flag} {prio}: sched_setscheduler failed: {e}");
    }
    Ok(())
}

/// Lock every page of the process, now and later, so a real-time loop never faults.
pub fn lock_memory(flag: &str) -> Result<()> {
    // SAFETY: mlockall takes flags only.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
        let e = errno();
        bail!(
            "{flag}: mlockall failed ({e}): it needs CAP_IPC_LOCK or RLIMIT_MEMLOCK above the process's size (now {} \
             bytes); set LimitMEMLOCK=infinity in the unit, or run with CAP_IPC_LOCK",
            rlimit(libc::RLIMIT_MEMLOCK)
        );
    }
    Ok(())
}

/// The threads of this process nobody named: the workers of the thread pools that the
/// model's matrix products run on (rayon's, and any a dependency builds), which inherit the
/// main thread's name. Each is renamed `lmoe-compute` and handed to `place`.
pub fn place_unnamed_threads(place: impl Fn(libc::pid_t) -> Result<()>) -> Result<usize> {
    let me = std::process::id();
    let all = threads(me);
    let Some(program) = all.iter().find(|t| t.tid == me).map(|t| t.name.clone()) else { return Ok(0) };
    let mut n = 0;
    for t in all.into_iter().filter(|t| t.tid != me && t.name == program) {
        place(t.tid as libc::pid_t)?;
        let _ = std::fs::write(format!("/proc/self/task/{}/comm", t.tid), "lmoe-compute");
        n += 1;
    }
    Ok(n)
}

/// One thread as /proc tells it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ThreadInfo {
    pub tid: u32,
    pub name: String,
    /// `other`, `fifo:P`, `rr:P`, `batch`, `idle`.
    pub policy: String,
    pub nice: i32,
    pub cpus: String,
}

/// Every thread of process `pid`: name, policy, nice and allowed CPUs, from
/// `/proc/PID/task/*/stat` and `status`.
pub fn threads(pid: u32) -> Vec<ThreadInfo> {
    let Ok(dir) = std::fs::read_dir(format!("/proc/{pid}/task")) else { return vec![] };
    let mut out: Vec<ThreadInfo> = dir
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let tid: u32 = e.file_name().to_str()?.parse().ok()?;
            let stat = std::fs::read_to_string(e.path().join("stat")).ok()?;
            // The name is in parentheses and may hold spaces: fields follow the last ')'.
            let (head, rest) = stat.rsplit_once(')')?;
            let name = head.split_once('(')?.1.to_string();
            let f: Vec<&str> = rest.split_whitespace().collect();
            // Fields 19 (nice), 40 (rt_priority), 41 (policy), counted from 1 with pid and
            // comm as 1 and 2: `rest` starts at field 3.
            let nice: i32 = f.get(19 - 3)?.parse().ok()?;
            let rt: i32 = f.get(40 - 3)?.parse().ok()?;
            let policy = match f.get(41 - 3)?.parse::<i32>().ok()? {
                libc::SCHED_OTHER => "other".to_string(),
                libc::SCHED_FIFO => format!("fifo:{rt}"),
                libc::SCHED_RR => format!("rr:{rt}"),
                libc::SCHED_BATCH => "batch".to_string(),
                libc::SCHED_IDLE => "idle".to_string(),
                p => format!("policy {p}"),
            };
            let status = std::fs::read_to_string(e.path().join("status")).ok()?;
            let cpus = status.lines().find_map(|l| l.strip_prefix("Cpus_allowed_list:"))?.trim().to_string();
            Some(ThreadInfo { tid, name, policy, nice, cpus })
        })
        .collect();
    out.sort_by_key(|t| t.tid);
    out
}

/// The threads of `pid` in one line, alike ones counted together:
/// `lmoe: other nice 0 cpus 0; compute x2: idle cpus 1; ...`.
pub fn summary(pid: u32) -> String {
    let mut groups: Vec<(String, usize)> = Vec::new();
    for t in threads(pid) {
        let prio = if t.policy == "other" || t.policy == "batch" {
            format!("{} nice {}", t.policy, t.nice)
        } else {
            t.policy.clone()
        };
        let key = format!("{}|{prio} cpus {}", t.name, t.cpus);
        match groups.iter_mut().find(|(k, _)| *k == key) {
            Some((_, n)) => *n += 1,
            None => groups.push((key, 1)),
        }
    }
    groups
        .iter()
        .map(|(k, n)| {
            let (name, what) = k.split_once('|').unwrap_or((k, ""));
            if *n > 1 {
                format!("{name} x{n}: {what}")
            } else {
                format!("{name}: {what}")
            }
        })
        .collect::<Vec<_>>()
        .join("; ")
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Name the calling thread (its `comm`, at most 15 bytes), so /proc and `top -H` tell the
    /// threads apart.
    fn name_thread(name: &str) {
        let mut b: Vec<u8> = name.bytes().take(15).collect();
        b.push(0);
        // SAFETY: PR_SET_NAME reads a NUL-terminated string of at most 16 bytes.
        unsafe { libc::prctl(libc::PR_SET_NAME, b.as_ptr() as libc::c_ulong, 0, 0, 0) };
    }

    #[test]
    fn cpu_lists_parse_and_print_as_taskset_writes_them() {
        let l: CpuList = "3,0-1,1".parse().unwrap();
        assert_eq!(l.0, vec![0, 1, 3]);
        assert_eq!(l.to_string(), "0-1,3");
        for bad in ["", "a", "2-1", "0-99999", "1,,2"] {
            assert!(bad.parse::<CpuList>().is_err(), "{bad}");
        }
    }

    #[test]
    fn priorities_parse_by_name() {
        assert_eq!("nice:10".parse::<Priority>(), Ok(Priority::Nice(10)));
        assert_eq!("idle".parse::<Priority>(), Ok(Priority::Idle));
        assert!("nice:20".parse::<Priority>().is_err());
        assert!("fifo".parse::<Priority>().is_err());
    }

    #[test]
    fn a_thread_reads_back_what_it_was_given() {
        let allowed = allowed_cpus();
        let first = CpuList(vec![allowed.0[0]]);
        let got = std::thread::spawn(move || {
            name_thread("placement-test");
            set_affinity(&first, &allowed, "--test").unwrap();
            set_priority(Priority::Nice(7), "--test").unwrap();
            let me = tid() as u32;
            let t = threads(std::process::id()).into_iter().find(|t| t.tid == me).unwrap();
            set_priority(Priority::Idle, "--test").unwrap();
            let idle = threads(std::process::id()).into_iter().find(|t| t.tid == me).unwrap();
            assert!(summary(std::process::id()).contains("placement-test: idle cpus"));
            (t, idle, first)
        })
        .join()
        .unwrap();
        let (t, idle, first) = got;
        assert_eq!((t.name.as_str(), t.policy.as_str(), t.nice), ("placement-test", "other", 7));
        assert_eq!(t.cpus, first.to_string());
        assert_eq!(idle.policy, "idle");
    }

    #[test]
    fn a_cpu_outside_the_cpuset_is_refused_by_name() {
        let allowed = allowed_cpus();
        let outside = CpuList(vec![libc::CPU_SETSIZE as usize - 1]);
        let e = set_affinity(&outside, &allowed, "--compute-cpus").unwrap_err().to_string();
        assert!(e.contains("--compute-cpus") && e.contains("not in this process's cpuset"), "{e}");
    }
}
