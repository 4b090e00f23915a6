//! CPU affinity: the model on CPUs of its own, the network threads on the rest.
//!
//! Under overload the async runtime's threads answer thousands of refusals
//! a second, and wherever they run they take the CPU from the inference
//! threads (which yield to them: `--worker-scheduling`). With
//! `--inference-cpus` each inference worker is kept to one CPU of the list,
//! the intra-op pool to the list, and the runtime's threads (network,
//! refusals, health, metrics, floorplan decoding) to the CPUs the process
//! may use outside it. Measured on 2 cores with the model on CPU 1 and
//! the load generator beside the network threads on CPU 0
//! (docs/performance.md, twenty-third round): at 10x the sustainable rate
//! the accepted frames' p99 was 0.74-1.25x the unloaded p99, against
//! 5.7-5.9x unpinned, for about half the closed-loop throughput (one core
//! runs the model instead of two). With `--network-cpus` the two sets may
//! overlap: a worker on a CPU the network threads share takes frames like
//! the others, but not while the pool sheds load, so the model keeps both
//! cores for throughput and, under a refusal storm, the frames it takes
//! run where nothing preempts them (at 10x overload 1.00-1.28x the
//! unloaded p99, at the unpinned closed-loop rate). That layout is the
//! default (`--network-cpus auto`, [`auto_network`]): the first eighth of
//! the CPUs, shared; `--network-cpus all` pins nothing.

use std::fmt;
use std::str::FromStr;

/// A set of CPU numbers, ascending, without repeats.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CpuList(Vec<usize>);

/// Linux's fixed-size `cpu_set_t` holds CPUs 0..1024.
pub const MAX_CPUS: usize = 1024;

impl CpuList {
    pub fn new(mut cpus: Vec<usize>) -> Self {
        cpus.sort_unstable();
        cpus.dedup();
        CpuList(cpus)
    }

    pub fn cpus(&self) -> &[usize] {
        &self.0
    }

    pub fn len(&self) -> usize {
        self.0.len()
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    pub fn contains(&self, cpu: usize) -> bool {
        self.0.binary_search(&cpu).is_ok()
    }

    /// The CPUs of `self` not in `other`.
    pub fn without(&self, other: &CpuList) -> CpuList {
        CpuList(self.0.iter().copied().filter(|&c| !other.contains(c)).collect())
    }

    /// The one-CPU list a worker numbered `index` is kept to (round robin).
    pub fn nth_wrapping(&self, index: usize) -> CpuList {
        CpuList(vec![self.0[index % self.0.len()]])
    }
}

impl fmt::Display for CpuList {
    /// As `taskset -c` and `/proc/*/status` write it: `0-3,6`.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut i = 0;
        while i < self.0.len() {
            let start = self.0[i];
            let mut end = start;
            while i + 1 < self.0.len() && self.0[i + 1] == end + 1 {
                i += 1;
                end += 1;
            }
            if start != self.0[0] {
                f.write_str(",")?;
            }
            if end == start {
                write!(f, "{start}")?;
            } else {
                write!(f, "{start}-{end}")?;
            }
            i += 1;
        }
        Ok(())
    }
}

impl FromStr for CpuList {
    type Err = String;

    /// `1`, `2-15`, `0,2,4-7`: CPU numbers and inclusive ranges.
    fn from_str(s: &str) -> Result<Self, String> {
        let number = |t: &str| {
            let t = t.trim();
            let n: usize =
                t.parse().map_err(|_| format!("`{t}` is not a CPU number (the list reads like 1 or 2-15,17)"))?;
            if n >= MAX_CPUS {
                return Err(format!("CPU {n} is beyond the {MAX_CPUS} CPUs an affinity mask holds"));
            }
            Ok(n)
        };
        let mut cpus = Vec::new();
        for part in s.split(',') {
            match part.split_once('-') {
                Some((a, b)) => {
                    let (a, b) = (number(a)?, number(b)?);
                    if a > b {
                        return Err(format!("the range {a}-{b} runs backwards"));
                    }
                    cpus.extend(a..=b);
                }
                None => cpus.push(number(part)?),
            }
        }
        Ok(CpuList::new(cpus))
    }
}

/// `--network-cpus`: where the threads that answer requests run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NetworkCpus {
    /// The default: on a host of two CPUs or more, the first eighth of
    /// them (one at least) shared with the model ([`auto_network`]);
    /// otherwise anywhere.
    Auto,
    /// Anywhere, as the model: nothing pinned.
    All,
    /// These CPUs.
    List(CpuList),
}

impl FromStr for NetworkCpus {
    type Err = String;

    /// `auto`, `all`, or a CPU list (`0`, `0-1`).
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim() {
            "auto" => Ok(NetworkCpus::Auto),
            "all" => Ok(NetworkCpus::All),
            list => list.parse().map(NetworkCpus::List).map_err(|e| format!("{e}; or `auto`, or `all`")),
        }
    }
}

impl fmt::Display for NetworkCpus {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NetworkCpus::Auto => f.write_str("auto"),
            NetworkCpus::All => f.write_str("all"),
            NetworkCpus::List(l) => l.fmt(f),
        }
    }
}

/// The network's CPUs that `--network-cpus auto` picks among `allowed`
/// (the CPUs this process may run on), given the parallelism the process
/// may use (`available_parallelism`, which counts a cgroup CPU quota): the
/// first eighth of them, one at least, to share with the model, so that
/// under a refusal storm the workers on the other CPUs run undisturbed
/// (`--network-cpus`). None, nothing pinned, on one CPU, and where a quota
/// allows fewer CPUs than the mask holds (a container on a large host):
/// there one worker per CPU of the mask would be too many.
pub fn auto_network(allowed: &CpuList, parallelism: usize) -> Option<CpuList> {
    if allowed.len() < 2 || parallelism != allowed.len() {
        return None;
    }
    Some(CpuList(allowed.cpus()[..allowed.len().div_ceil(8)].to_vec()))
}

/// Where the server's threads run: the model's CPUs and the network's.
/// They overlap only when both are given (`--network-cpus`); a worker on a
/// shared CPU stands aside while the server sheds load.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CpuLayout {
    pub inference: CpuList,
    pub network: CpuList,
}

impl CpuLayout {
    /// The layout of `inference` and `network` within `allowed` (the CPUs
    /// this process may use): either one alone takes the rest for the
    /// other; each side needs one CPU at least, and the model one that is
    /// not the network's.
    pub fn split(
        allowed: &CpuList,
        inference: Option<&CpuList>,
        network: Option<&CpuList>,
    ) -> Result<CpuLayout, String> {
        for (flag, list) in [("--inference-cpus", inference), ("--network-cpus", network)] {
            if let Some(cpu) = list.and_then(|l| l.cpus().iter().find(|&&c| !allowed.contains(c))) {
                let list = list.map(ToString::to_string).unwrap_or_default();
                return Err(format!("{flag} {list}: CPU {cpu} is not one this process may run on ({allowed})"));
            }
        }
        let layout = match (inference, network) {
            (Some(i), Some(n)) => CpuLayout { inference: i.clone(), network: n.clone() },
            (Some(i), None) => CpuLayout { inference: i.clone(), network: allowed.without(i) },
            (None, Some(n)) => CpuLayout { inference: allowed.clone(), network: n.clone() },
            (None, None) => CpuLayout { inference: allowed.clone(), network: allowed.clone() },
        };
        if layout.network.is_empty() {
            return Err(format!(
                "--inference-cpus {} takes every CPU this process may run on ({allowed}); leave one at least for \
                 the threads that answer requests",
                layout.inference
            ));
        }
        if layout.inference.without(&layout.network).is_empty() && (inference.is_some() || network.is_some()) {
            return Err(format!(
                "the model's CPUs ({}) are all the network's (--network-cpus {}); give the model one of its own",
                layout.inference, layout.network
            ));
        }
        Ok(layout)
    }

    /// [`CpuLayout::split`] of the CPUs this process may run on now.
    pub fn for_this_process(inference: Option<&CpuList>, network: Option<&CpuList>) -> Result<CpuLayout, String> {
        let allowed = allowed().map_err(|e| format!("cannot read this process's CPUs: {e}"))?;
        CpuLayout::split(&allowed, inference, network)
    }

    /// The CPUs of inference worker `index`, and whether the network
    /// threads share its CPU: the model's own CPUs first, one each, then
    /// the shared ones, in turn. A worker on a shared CPU may also run on
    /// the model's own: a frame it holds when a refusal storm starts then
    /// moves off the CPU the refusals fill (kept to the shared CPU alone,
    /// one such frame took 2.2 s under SCHED_IDLE).
    pub fn worker_cpu(&self, index: usize) -> (CpuList, bool) {
        let own = self.inference.without(&self.network);
        let order: Vec<usize> =
            own.cpus().iter().chain(self.inference.cpus().iter().filter(|&&c| !own.contains(c))).copied().collect();
        let cpu = order[index % order.len()];
        if self.network.contains(cpu) {
            (CpuList::new(own.cpus().iter().copied().chain([cpu]).collect()), true)
        } else {
            (CpuList(vec![cpu]), false)
        }
    }
}

/// The CPUs the calling thread may run on.
#[cfg(target_os = "linux")]
pub fn allowed() -> std::io::Result<CpuList> {
    // SAFETY: a zeroed cpu_set_t is an empty set; the call writes at most its size.
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        if libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set) != 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(CpuList((0..MAX_CPUS).filter(|&c| libc::CPU_ISSET(c, &set)).collect()))
    }
}

/// Keeps the calling thread (and the threads it starts from now on) to `cpus`.
#[cfg(target_os = "linux")]
pub fn pin_current_thread(cpus: &CpuList) -> std::io::Result<()> {
    // SAFETY: as above; pid 0 is the calling thread; every CPU is < MAX_CPUS (parsing checks it).
    unsafe {
        let mut set: libc::cpu_set_t = std::mem::zeroed();
        for &c in cpus.cpus() {
            libc::CPU_SET(c, &mut set);
        }
        if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) != 0 {
            return Err(std::io::Error::last_os_error());
        }
    }
    Ok(())
}

#[cfg(not(target_os = "linux"))]
pub fn allowed() -> std::io::Result<CpuList> {
    Err(std::io::Error::new(std::io::ErrorKind::Unsupported, "CPU affinity is set on Linux only"))
}

#[cfg(not(target_os = "linux"))]
pub fn pin_current_thread(_cpus: &CpuList) -> std::io::Result<()> {
    Err(std::io::Error::new(std::io::ErrorKind::Unsupported, "CPU affinity is set on Linux only"))
}

/// [`pin_current_thread`], a failure logged: the thread runs on unpinned.
pub fn pin_or_warn(cpus: &CpuList, what: &str) {
    if let Err(e) = pin_current_thread(cpus) {
        tracing::warn!(cpus = %cpus, error = %e, "could not keep the {what} to its CPUs");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn list(s: &str) -> CpuList {
        s.parse().unwrap()
    }

    #[test]
    fn lists_parse_as_taskset_writes_them_and_print_back() {
        assert_eq!(list("1").cpus(), &[1]);
        assert_eq!(list("0,2,4-7").cpus(), &[0, 2, 4, 5, 6, 7]);
        assert_eq!(list(" 3 , 1-2,2").cpus(), &[1, 2, 3], "sorted, repeats dropped, spaces allowed");
        assert_eq!(list("0,2,4-7").to_string(), "0,2,4-7");
        assert_eq!(list("5,1-3,9").to_string(), "1-3,5,9");
        assert_eq!(list("1023").cpus(), &[1023]);
    }

    #[test]
    fn bad_lists_say_what_is_wrong() {
        let err = |s: &str| s.parse::<CpuList>().unwrap_err();
        assert!(err("").contains("is not a CPU number"));
        assert!(err("a").contains("`a` is not a CPU number"));
        assert!(err("1,,2").contains("is not a CPU number"));
        assert!(err("-1").contains("is not a CPU number"));
        assert!(err("3-1").contains("runs backwards"));
        assert!(err("1024").contains("beyond the 1024 CPUs"));
    }

    #[test]
    fn the_layout_keeps_the_model_to_its_cpus_and_the_rest_to_the_others() {
        let allowed = list("0-3");
        let split =
            |i: Option<&str>, n: Option<&str>| CpuLayout::split(&allowed, i.map(list).as_ref(), n.map(list).as_ref());
        let layout = split(Some("2-3"), None).unwrap();
        assert_eq!(layout, CpuLayout { inference: list("2-3"), network: list("0-1") });
        assert_eq!((layout.worker_cpu(0), layout.worker_cpu(3)), ((list("2"), false), (list("3"), false)));
        let outside = split(Some("3-4"), None).unwrap_err();
        assert!(outside.contains("--inference-cpus 3-4: CPU 4 is not one this process may run on (0-3)"), "{outside}");
        let outside = split(None, Some("7")).unwrap_err();
        assert!(outside.contains("--network-cpus 7: CPU 7"), "{outside}");
        let all = split(Some("0-3"), None).unwrap_err();
        assert!(all.contains("takes every CPU"), "{all}");
        assert_eq!(list("2-3").nth_wrapping(0), list("2"));
        assert_eq!(list("2-3").nth_wrapping(3), list("3"));
    }

    #[test]
    fn network_cpus_alone_share_their_cpus_with_the_model() {
        let allowed = list("0-1");
        let layout = CpuLayout::split(&allowed, None, Some(&list("0"))).unwrap();
        assert_eq!(layout, CpuLayout { inference: list("0-1"), network: list("0") });
        assert_eq!(layout.worker_cpu(0), (list("1"), false), "the model's own CPU first");
        assert_eq!(layout.worker_cpu(1), (list("0-1"), true), "worker 1 shares CPU 0 with the network, may move to 1");
        assert_eq!(layout.worker_cpu(2), (list("1"), false));
        let both = CpuLayout::split(&list("0-3"), Some(&list("1-3")), Some(&list("0-1"))).unwrap();
        let cpus: Vec<_> = (0..3).map(|i| both.worker_cpu(i)).collect();
        assert_eq!(cpus, [(list("2"), false), (list("3"), false), (list("1-3"), true)]);
        let none_own = CpuLayout::split(&allowed, Some(&list("0")), Some(&list("0-1"))).unwrap_err();
        assert!(none_own.contains("give the model one of its own"), "{none_own}");
        let none_own = CpuLayout::split(&allowed, None, Some(&list("0-1"))).unwrap_err();
        assert!(none_own.contains("give the model one of its own"), "{none_own}");
    }

    #[test]
    fn auto_shares_the_first_eighth_of_the_cpus_with_the_network() {
        assert_eq!(auto_network(&list("0-1"), 2), Some(list("0")));
        assert_eq!(auto_network(&list("0-7"), 8), Some(list("0")));
        assert_eq!(auto_network(&list("0-15"), 16), Some(list("0-1")));
        assert_eq!(auto_network(&list("4-6,9"), 4), Some(list("4")), "the first of the CPUs allowed");
        assert_eq!(auto_network(&list("3"), 1), None, "one CPU: nothing to share");
        assert_eq!(auto_network(&list("0-63"), 2), None, "a quota of 2 CPUs in a mask of 64: unpinned");
        let layout = CpuLayout::split(&list("0-1"), None, auto_network(&list("0-1"), 2).as_ref()).unwrap();
        assert_eq!(layout.worker_cpu(0), (list("1"), false));
        assert_eq!(layout.worker_cpu(1), (list("0-1"), true));
        assert_eq!("auto".parse::<NetworkCpus>(), Ok(NetworkCpus::Auto));
        assert_eq!("all".parse::<NetworkCpus>(), Ok(NetworkCpus::All));
        assert_eq!("0-1".parse::<NetworkCpus>(), Ok(NetworkCpus::List(list("0-1"))));
        let bad = "x".parse::<NetworkCpus>().unwrap_err();
        assert!(bad.contains("`x` is not a CPU number") && bad.contains("or `auto`, or `all`"), "{bad}");
        assert_eq!(NetworkCpus::List(list("0,2-3")).to_string(), "0,2-3");
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn a_pinned_thread_runs_on_its_cpu_and_the_caller_keeps_its_own() {
        let before = allowed().unwrap();
        let first = before.nth_wrapping(0);
        let seen = std::thread::spawn(move || {
            pin_current_thread(&first).unwrap();
            // a thread started from the pinned one inherits its mask
            let child = std::thread::spawn(|| allowed().unwrap()).join().unwrap();
            (allowed().unwrap(), child)
        })
        .join()
        .unwrap();
        assert_eq!(seen.0, before.nth_wrapping(0));
        assert_eq!(seen.1, before.nth_wrapping(0));
        assert_eq!(allowed().unwrap(), before, "the test thread kept its CPUs");
    }
}
