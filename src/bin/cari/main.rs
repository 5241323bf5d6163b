//! `cari` command line: parses arguments (`args`) and calls the library (`commands`).
//! Nothing below `main.rs` looks at raw flags.

mod args;
mod commands;

use args::{Cli, LogFormat};
use clap::Parser;

/// Logs on stderr: `-v`/`-q` pick the level unless `CARI_LOG` sets a filter
/// (`info`, `cari::pipeline=debug,warn`: tracing-subscriber's `Targets` syntax). A filter
/// that does not parse is an error, not a silent fallback to the default level.
/// `Targets` rather than `EnvFilter`: the same `target=level` directives without span-field
/// matching, which nobody here used and which built a regex engine into every binary.
fn init_logging(cli: &Cli) -> anyhow::Result<()> {
    use tracing_subscriber::filter::Targets;
    use tracing_subscriber::prelude::*;
    let level = if cli.quiet {
        "warn"
    } else {
        match cli.verbose {
            0 => "info",
            1 => "debug",
            _ => "trace",
        }
    };
    let filter: Targets = match std::env::var("CARI_LOG") {
        Ok(s) => s.parse().map_err(|e| {
            anyhow::anyhow!("CARI_LOG={s:?}: {e} (expected directives such as `debug` or `cari::pipeline=debug,warn`)")
        })?,
        Err(_) => level.parse().expect("a fixed level parses"),
    };
    let fmt = tracing_subscriber::fmt::layer().with_writer(std::io::stderr).with_target(false);
    match cli.log_format {
        LogFormat::Text => tracing_subscriber::registry().with(fmt.with_filter(filter)).init(),
        LogFormat::Json => tracing_subscriber::registry().with(fmt.json().with_filter(filter)).init(),
    }
    Ok(())
}

/// Training allocates and frees many 100 KB–3 MB buffers per step. glibc serves those with
/// mmap and trims the heap on free, so every step page-faults fresh zeroed memory (15% of a
/// CVAE step in `perf`). Raising both thresholds keeps them on the heap and reused.
fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only adjusts allocator parameters; called once before any threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 64 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 256 << 20);
    }
}

/// `cari … | head` closes the pipe early. Rust ignores SIGPIPE, so the next `println!` would
/// panic (exit 101); with the default action restored the process ends quietly as Unix tools
/// do. Every stage writes to a temp dir and renames, so an interrupted command leaves no
/// partial output.
fn quiet_broken_pipe() {
    #[cfg(unix)]
    // SAFETY: restores the default disposition of one signal before any threads start.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// MuJoCo prints every warning to stderr, past our log's format and level (15 520 lines for
/// one unstable 200-row dataset), and appends each to `MUJOCO_LOG.TXT` in the working
/// directory. Its messages go to our log instead.
fn route_mujoco_messages() {
    use mujoco_rs::wrappers::mj_logging::{MjLogMessage, MjtLogLevel, log_config, set_log_config};
    // An unstable model warns once per solver iteration (100 lines for one diverged step), and
    // the env's own error says what it means: the first warning is shown, the rest at `-v`.
    static WARNED: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);
    fn handler(m: &MjLogMessage) {
        let subject = m.subject();
        match m.level() {
            MjtLogLevel::mjLOG_ERROR => tracing::error!(target: "mujoco", "{subject}"),
            MjtLogLevel::mjLOG_WARNING if !WARNED.swap(true, std::sync::atomic::Ordering::Relaxed) => {
                tracing::warn!(target: "mujoco", "MuJoCo: {subject} (its further warnings at -v)")
            }
            _ => tracing::debug!(target: "mujoco", "MuJoCo: {subject}"),
        }
    }
    // SAFETY: called once at the start of main, before any thread exists or any model is
    // loaded. The hook turns every info topic on (per-step timing messages among them); they
    // are turned off again, as MuJoCo's default has them.
    unsafe {
        mujoco_rs::logging::set_log_handler(handler);
        set_log_config(log_config().with_topics(0));
    }
}

fn main() {
    tune_allocator();
    quiet_broken_pipe();
    route_mujoco_messages();
    let cli = Cli::parse();
    // For tests of the argument parser (`tests/config.rs`): stop once the flags are accepted,
    // so probing every flag with good and bad values runs nothing.
    if std::env::var_os("CARI_CHECK_ARGS").is_some() {
        eprintln!("arguments accepted (CARI_CHECK_ARGS is set: nothing runs)");
        return;
    }
    if let Err(e) = init_logging(&cli) {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
    cari::pipeline::set_full_verify(cli.verify);
    if let Some(n) = cli.threads {
        rayon::ThreadPoolBuilder::new().num_threads(n).build_global().expect("thread pool set once");
    }
    if let Err(e) = commands::run(cli.cmd, cli.threads) {
        let code = e.downcast_ref::<cari::Error>().map_or(1, |e| e.exit_code());
        eprintln!("error: {e:#}");
        std::process::exit(code);
    }
}
