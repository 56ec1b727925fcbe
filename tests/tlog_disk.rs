//! The tlog writer on real files that fill: a file-size limit (RLIMIT_FSIZE, in a child
//! process of this test binary, so the limit touches nothing else) and, when the test runs
//! as root, a 64 KiB tmpfs. In both the flight goes on, logging stops and says so, resumes
//! when space returns, and the file holds whole records only.

use std::path::{Path, PathBuf};
use std::process::Command;

use boxtrack::link::messages::heartbeat;
use boxtrack::tlog::{LogState, TlogNotice, TlogReader, TlogWriter};

const CHILD_ENV: &str = "BOXTRACK_TLOG_FSIZE_CHILD";
/// The soft file-size limit in the child (bytes).
const LIMIT: u64 = 64 * 1024;

/// Every record of the file, which must read to the end: no corruption, no torn tail.
fn whole_records(path: &Path) -> Vec<u64> {
    let mut r = TlogReader::open(path).unwrap();
    let times: Vec<u64> = r.by_ref().map(|rec| rec.expect("no corruption").t_unix_us).collect();
    assert!(!r.truncated_tail(), "{} ends in a torn record", path.display());
    times
}

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("boxtrack-tlog-disk-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn set_fsize_limit(soft: u64) {
    let mut lim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: plain syscalls on a local struct.
    unsafe {
        assert_eq!(libc::getrlimit(libc::RLIMIT_FSIZE, &mut lim), 0);
        lim.rlim_cur = soft.min(lim.rlim_max);
        assert_eq!(libc::setrlimit(libc::RLIMIT_FSIZE, &lim), 0);
    }
}

/// Runs in the child (`CHILD_ENV` set): writes past the limit, lifts it, writes more.
/// Prints `written lost` on stdout.
#[test]
fn fsize_child() {
    let Ok(path) = std::env::var(CHILD_ENV) else { return };
    // SAFETY: ignoring a signal; the default action of SIGXFSZ would kill the process
    // instead of letting write(2) return EFBIG.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
    set_fsize_limit(LIMIT);
    let mut w = TlogWriter::create(&path).unwrap();
    let mut t = 0u64;
    let mut write = |w: &mut TlogWriter, n: u64| {
        for _ in 0..n {
            t += 1;
            w.write_record(t, 1, &heartbeat()).unwrap();
        }
    };
    // 4000 records × 29 B = 116 kB: past the limit, the last write is cut mid-record
    write(&mut w, 4000);
    assert!(w.flush().is_err(), "the limit was hit");
    assert_eq!(w.health().state, LogState::Stopped);
    let said = w.poll_health().expect("a notice");
    assert!(matches!(said, TlogNotice::Stopped { .. }), "{said}");
    assert!(said.to_string().len() <= 50, "fits a STATUSTEXT: {said}");
    // The limit lifted: "space returns"
    set_fsize_limit(u64::MAX);
    write(&mut w, 1000);
    w.flush().unwrap();
    assert!(matches!(w.poll_health(), Some(TlogNotice::Resumed { .. })));
    let s = w.finish().unwrap();
    println!("RESULT {} {}", s.written, s.lost);
}

#[test]
fn a_file_size_limit_stops_logging_and_it_resumes_whole_when_lifted() {
    if std::env::var(CHILD_ENV).is_ok() {
        return;
    }
    let dir = tmp_dir("fsize");
    let path = dir.join("limited.tlog");
    let out = Command::new(std::env::current_exe().unwrap())
        .args(["--exact", "fsize_child", "--nocapture", "--test-threads=1"])
        .env(CHILD_ENV, &path)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "child failed: {}\n{stdout}\n{}", out.status, String::from_utf8_lossy(&out.stderr));
    let line = stdout.lines().find_map(|l| l.split("RESULT ").nth(1)).expect("the child's result");
    let nums: Vec<u64> = line.split(' ').map(|n| n.parse().unwrap()).collect();
    let (written, lost) = (nums[0], nums[1]);
    assert_eq!(written + lost, 5000);
    // THEN the file holds exactly the records written, each whole, the gap where the limit was
    let times = whole_records(&path);
    assert_eq!(times.len() as u64, written);
    let before = (LIMIT / 29) as usize;
    assert_eq!(times[before - 1], before as u64, "everything up to the limit");
    assert_eq!(times[before], 4001, "then the first record after the limit was lifted");
    assert_eq!(times.len(), before + 1000);
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Unmounts and removes the tmpfs however the test ends.
struct Tmpfs(PathBuf);

impl Drop for Tmpfs {
    fn drop(&mut self) {
        let c = std::ffi::CString::new(self.0.as_os_str().as_encoded_bytes()).unwrap();
        // SAFETY: a syscall on a valid C string.
        unsafe {
            libc::umount(c.as_ptr());
        }
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[test]
fn a_full_tmpfs_stops_logging_and_it_resumes_when_space_returns() {
    if std::env::var(CHILD_ENV).is_ok() {
        return;
    }
    // SAFETY: reads the effective uid.
    if unsafe { libc::geteuid() } != 0 {
        eprintln!("skipped: mounting a tmpfs needs root (the RLIMIT_FSIZE test covers the same path)");
        return;
    }
    let dir = tmp_dir("tmpfs");
    let ok = Command::new("mount").args(["-t", "tmpfs", "-o", "size=64k", "tmpfs"]).arg(&dir).status();
    if !ok.is_ok_and(|s| s.success()) {
        eprintln!("skipped: cannot mount a tmpfs here");
        let _ = std::fs::remove_dir_all(&dir);
        return;
    }
    let fs = Tmpfs(dir.clone());
    // GIVEN a 64 KiB disk, 16 KiB of it taken by another file
    let filler = dir.join("filler");
    std::fs::write(&filler, vec![0u8; 16 * 1024]).unwrap();
    let path = dir.join("flight.tlog");
    let mut w = TlogWriter::create(&path).unwrap();
    // WHEN 100 kB of records are written THEN the disk fills and logging stops
    let mut t = 0;
    for _ in 0..3500 {
        t += 1;
        w.write_record(t, 1, &heartbeat()).unwrap();
    }
    assert!(w.flush().is_err());
    assert!(matches!(w.poll_health(), Some(TlogNotice::Stopped { .. })));
    let stopped_at = whole_records(&path).len();
    assert!(stopped_at > 1000, "{stopped_at}");
    // WHEN space returns THEN the records that follow are written after the last whole one
    std::fs::remove_file(&filler).unwrap();
    for _ in 0..200 {
        t += 1;
        w.write_record(t, 1, &heartbeat()).unwrap();
    }
    w.flush().unwrap();
    assert!(matches!(w.poll_health(), Some(TlogNotice::Resumed { .. })));
    let s = w.finish().unwrap();
    let times = whole_records(&path);
    assert_eq!(times.len() as u64, s.written);
    assert_eq!(times.len(), stopped_at + 200);
    assert_eq!(times[stopped_at], 3501);
    assert_eq!(s.written + s.lost, 3700);
    drop(fs);
    assert!(!dir.exists());
}
