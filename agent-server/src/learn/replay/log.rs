//! Replay on disk: every stored episode, and every `replay.flush_every` steps of an
//! episode still open, appended to segment files (`seg-<n>.log`, one new segment per
//! start, rolled at 64 MiB). Each record is framed by its length and a CRC32 of its
//! payload, so a torn write at a file's end (a `kill -9`, a full disk) is detected and
//! dropped, never loaded as data.
//!
//! An open episode is written in parts (its steps since the last part) under a key; its
//! end record carries the rest, its final observation and its length. Reloading joins the
//! parts of each key: an episode with its end is whole; one without (its server died) is
//! kept up to its last complete transition, as truncated, as a close would have kept it.
//!
//! The oldest segments are deleted once the newer ones hold the replay's capacity, so the
//! folder holds at most the capacity plus one segment.
use std::collections::{HashMap, VecDeque};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Read, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use super::{Episode, Frames};

/// A segment is closed and a new one begun past this size.
const SEGMENT_BYTES: u64 = 64 << 20;
/// No record is larger (a 10 000-step 256x256x3 episode is under 2 GiB).
const MAX_RECORD: u32 = 1 << 31;

/// Steps `first..first + n` of one episode: `o_t`, `a_t`, `u_t` and `r_t` of each.
#[derive(Debug, Clone, PartialEq)]
pub struct Steps {
    pub first: u32,
    pub obs: Frames,
    pub actions: Vec<f32>,
    pub inputs: Vec<f32>,
    pub rewards: Vec<f32>,
}

impl Steps {
    /// Steps `from..` of an episode's flat buffers, as many as have their reward;
    /// `(o, a, u)` are the values one step holds of observation, action and input.
    pub fn cut(
        obs: &Frames,
        actions: &[f32],
        inputs: &[f32],
        rewards: &[f32],
        (o, a, u): (usize, usize, usize),
        from: usize,
    ) -> Steps {
        let n = rewards.len();
        let from = from.min(n);
        Steps {
            first: from as u32,
            obs: frames_slice(obs, from * o, n * o),
            actions: actions[from * a..n * a].to_vec(),
            inputs: inputs[from * u..n * u].to_vec(),
            rewards: rewards[from..n].to_vec(),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub enum Record {
    /// Steps of an episode still open.
    Part { key: u64, ingested: u64, steps: Steps },
    /// The episode's last steps (those no part holds), its length (it may be shorter
    /// than what the parts hold: a session that closes keeps only complete transitions),
    /// and its final observation `o_len`.
    End { key: u64, ingested: u64, steps: Steps, len: u32, last: Frames, terminated: bool, truncated: bool },
}

/// The append side, owned by the acting thread.
pub struct ReplayLog {
    dir: PathBuf,
    file: BufWriter<File>,
    segment: u64,
    written: u64,
    /// Segments on disk, oldest first, with the transitions their records hold.
    segments: VecDeque<(u64, u64)>,
    capacity: u64,
}

/// What reloading found.
pub struct Loaded {
    /// Oldest first.
    pub episodes: Vec<Episode>,
    /// The largest env-step count any record was written at.
    pub ingested: u64,
    /// What was dropped, and why (a torn tail, a corrupt record).
    pub dropped: Vec<String>,
}

impl ReplayLog {
    /// Reads `dir`'s segments, then opens a new segment for appending.
    pub fn open(dir: &Path, capacity: u64) -> Result<(ReplayLog, Loaded)> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating the replay folder {}", dir.display()))?;
        let mut numbers = segment_numbers(dir)?;
        numbers.sort_unstable();
        let mut assembler = Assembler::default();
        let mut segments = VecDeque::new();
        for &n in &numbers {
            let path = segment_path(dir, n);
            let steps = read_segment(&path, &mut assembler)?;
            segments.push_back((n, steps));
        }
        let loaded = assembler.finish();
        let segment = numbers.last().map_or(1, |n| n + 1);
        let file = create(dir, segment)?;
        segments.push_back((segment, 0));
        Ok((ReplayLog { dir: dir.to_path_buf(), file, segment, written: 0, segments, capacity }, loaded))
    }

    /// Appends one record; the bytes reach the OS before this returns (a `kill -9` of
    /// the server loses nothing written; a power loss may lose the page cache's tail).
    pub fn append(&mut self, record: &Record) -> Result<()> {
        let payload = encode(record);
        let crc = crc32fast::hash(&payload);
        self.file.write_all(&(payload.len() as u32).to_le_bytes())?;
        self.file.write_all(&crc.to_le_bytes())?;
        self.file.write_all(&payload)?;
        self.file.flush().context("writing the replay log")?;
        self.written += 8 + payload.len() as u64;
        let steps = match record {
            Record::Part { steps, .. } | Record::End { steps, .. } => steps.rewards.len() as u64,
        };
        self.segments.back_mut().expect("the open segment").1 += steps;
        if self.written >= SEGMENT_BYTES {
            self.segment += 1;
            self.file = create(&self.dir, self.segment)?;
            self.written = 0;
            self.segments.push_back((self.segment, 0));
        }
        self.evict();
        Ok(())
    }

    /// Deletes the oldest segments while the newer ones alone hold the capacity.
    fn evict(&mut self) {
        while self.segments.len() > 1 {
            let total: u64 = self.segments.iter().map(|(_, s)| s).sum();
            let (oldest, steps) = self.segments[0];
            if total - steps < self.capacity {
                break;
            }
            let _ = std::fs::remove_file(segment_path(&self.dir, oldest));
            self.segments.pop_front();
        }
    }
}

fn segment_path(dir: &Path, n: u64) -> PathBuf {
    dir.join(format!("seg-{n:09}.log"))
}

fn segment_numbers(dir: &Path) -> Result<Vec<u64>> {
    let mut out = vec![];
    for entry in std::fs::read_dir(dir).with_context(|| format!("listing {}", dir.display()))? {
        let name = entry?.file_name().to_string_lossy().to_string();
        if let Some(n) = name.strip_prefix("seg-").and_then(|r| r.strip_suffix(".log")).and_then(|d| d.parse().ok()) {
            out.push(n);
        }
    }
    Ok(out)
}

fn create(dir: &Path, n: u64) -> Result<BufWriter<File>> {
    let path = segment_path(dir, n);
    let file = OpenOptions::new().create_new(true).append(true).open(&path);
    Ok(BufWriter::with_capacity(1 << 20, file.with_context(|| format!("creating {}", path.display()))?))
}

/// Feeds a segment's good records to `assembler`; stops at the first torn or corrupt one
/// (reported, and cut off the file so that nothing reads it again). Returns the
/// transitions its good records hold.
fn read_segment(path: &Path, assembler: &mut Assembler) -> Result<u64> {
    let meta = std::fs::metadata(path).with_context(|| format!("reading {}", path.display()))?;
    if !meta.is_file() {
        bail!("{} is not a regular file", path.display());
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    File::open(path)?.read_to_end(&mut bytes).with_context(|| format!("reading {}", path.display()))?;
    let (mut at, mut steps) = (0usize, 0u64);
    while at < bytes.len() {
        let why = match frame(&bytes[at..]) {
            Ok((payload, size)) => match decode(payload) {
                Ok(record) => {
                    steps += assembler.add(record);
                    at += size;
                    continue;
                }
                Err(e) => format!("a record that does not decode ({e:#})"),
            },
            Err(why) => why,
        };
        let name = path.file_name().unwrap_or_default().to_string_lossy();
        assembler.dropped.push(format!("{name}: dropped {} bytes from offset {at}: {why}", bytes.len() - at));
        // Cut it off, so that a later start does not report it again.
        if let Ok(f) = OpenOptions::new().write(true).open(path) {
            let _ = f.set_len(at as u64);
        }
        break;
    }
    Ok(steps)
}

/// One framed record at the start of `bytes`: its payload and its size with the frame.
fn frame(bytes: &[u8]) -> Result<(&[u8], usize), String> {
    if bytes.len() < 8 {
        return Err("a torn record header".into());
    }
    let len = u32::from_le_bytes(bytes[0..4].try_into().expect("4 bytes"));
    let crc = u32::from_le_bytes(bytes[4..8].try_into().expect("4 bytes"));
    if len > MAX_RECORD || 8 + len as usize > bytes.len() {
        return Err(format!("a torn record ({len} bytes announced, {} there)", bytes.len() - 8));
    }
    let payload = &bytes[8..8 + len as usize];
    if crc32fast::hash(payload) != crc {
        return Err("a record whose checksum does not match".into());
    }
    Ok((payload, 8 + len as usize))
}

/// Joins parts into episodes.
#[derive(Default)]
struct Assembler {
    open: HashMap<u64, (u64, Steps)>,
    /// Keys in the order they were first seen, for the episodes left open.
    order: Vec<u64>,
    episodes: Vec<Episode>,
    ingested: u64,
    dropped: Vec<String>,
}

impl Assembler {
    /// Takes a record; returns the transitions it holds.
    fn add(&mut self, record: Record) -> u64 {
        let (key, ingested, steps) = match &record {
            Record::Part { key, ingested, steps } | Record::End { key, ingested, steps, .. } => {
                (*key, *ingested, steps)
            }
        };
        self.ingested = self.ingested.max(ingested);
        let n = steps.rewards.len() as u64;
        let joined = match self.open.remove(&key) {
            Some((seq, mut so_far)) if so_far.first + so_far.rewards.len() as u32 == steps.first => {
                so_far.obs.extend(&steps.obs);
                so_far.actions.extend_from_slice(&steps.actions);
                so_far.inputs.extend_from_slice(&steps.inputs);
                so_far.rewards.extend_from_slice(&steps.rewards);
                Some((seq, so_far))
            }
            None if steps.first == 0 => {
                self.order.push(key);
                Some((self.order.len() as u64, steps.clone()))
            }
            // Its start was in a segment deleted since (evicted): the rest is dropped too.
            _ => None,
        };
        match (record, joined) {
            (Record::Part { .. }, Some(joined)) => {
                self.open.insert(key, joined);
            }
            (Record::End { len, last, terminated, truncated, .. }, Some((_, s))) => {
                if let Some(ep) = episode(s, len as usize, last, terminated, truncated) {
                    self.episodes.push(ep);
                }
            }
            _ => {}
        }
        n
    }

    /// Episodes left open (their server died) keep their complete transitions: the last
    /// step's next observation never came, so that step goes.
    fn finish(mut self) -> Loaded {
        let mut open: Vec<(u64, Steps)> = self.open.into_values().collect();
        open.sort_by_key(|(seq, _)| *seq);
        for (_, s) in open {
            let n = s.rewards.len();
            if n < 2 {
                continue;
            }
            let per = s.obs.len() / n;
            let last = frames_slice(&s.obs, (n - 1) * per, n * per);
            if let Some(ep) = episode(s, n - 1, last, false, true) {
                self.episodes.push(ep);
            }
        }
        Loaded { episodes: self.episodes, ingested: self.ingested, dropped: self.dropped }
    }
}

/// Steps 0..len of `s` and the final observation, as an episode.
fn episode(s: Steps, len: usize, last: Frames, terminated: bool, truncated: bool) -> Option<Episode> {
    let n = s.rewards.len();
    if len == 0 || len > n {
        return None;
    }
    let (a, u, o) = (s.actions.len() / n, s.inputs.len() / n, s.obs.len() / n);
    let mut obs = s.obs;
    obs.truncate(len * o);
    obs.extend(&last);
    let mut ep = Episode { obs, actions: s.actions, inputs: s.inputs, rewards: s.rewards, terminated, truncated };
    ep.actions.truncate(len * a);
    ep.inputs.truncate(len * u);
    ep.rewards.truncate(len);
    Some(ep)
}

/// Values `from..to` of `frames`.
pub fn frames_slice(frames: &Frames, from: usize, to: usize) -> Frames {
    match frames {
        Frames::U8(v) => Frames::U8(v[from..to].to_vec()),
        Frames::F32(v) => Frames::F32(v[from..to].to_vec()),
    }
}

fn encode(record: &Record) -> Vec<u8> {
    let mut out = Vec::new();
    let (kind, key, ingested, steps) = match record {
        Record::Part { key, ingested, steps } => (1u8, key, ingested, steps),
        Record::End { key, ingested, steps, .. } => (2u8, key, ingested, steps),
    };
    out.push(kind);
    out.extend_from_slice(&key.to_le_bytes());
    out.extend_from_slice(&ingested.to_le_bytes());
    out.extend_from_slice(&steps.first.to_le_bytes());
    put_frames(&mut out, &steps.obs);
    for v in [&steps.actions, &steps.inputs, &steps.rewards] {
        put_floats(&mut out, v);
    }
    if let Record::End { len, last, terminated, truncated, .. } = record {
        out.extend_from_slice(&len.to_le_bytes());
        put_frames(&mut out, last);
        out.push(*terminated as u8);
        out.push(*truncated as u8);
    }
    out
}

fn put_frames(out: &mut Vec<u8>, frames: &Frames) {
    match frames {
        Frames::U8(v) => {
            out.push(0);
            out.extend_from_slice(&(v.len() as u32).to_le_bytes());
            out.extend_from_slice(v);
        }
        Frames::F32(v) => {
            out.push(1);
            put_floats(out, v);
        }
    }
}

fn put_floats(out: &mut Vec<u8>, v: &[f32]) {
    out.extend_from_slice(&(v.len() as u32).to_le_bytes());
    for x in v {
        out.extend_from_slice(&x.to_le_bytes());
    }
}

/// Reads what `encode` wrote.
struct Reader<'a>(&'a [u8]);

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8]> {
        if self.0.len() < n {
            bail!("it ends early");
        }
        let (head, rest) = self.0.split_at(n);
        self.0 = rest;
        Ok(head)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into()?))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into()?))
    }
    fn floats(&mut self) -> Result<Vec<f32>> {
        let n = self.u32()? as usize;
        Ok(self.take(4 * n)?.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect())
    }
    fn frames(&mut self) -> Result<Frames> {
        match self.u8()? {
            0 => {
                let n = self.u32()? as usize;
                Ok(Frames::U8(self.take(n)?.to_vec()))
            }
            1 => Ok(Frames::F32(self.floats()?)),
            k => bail!("unknown frame kind {k}"),
        }
    }
}

fn decode(payload: &[u8]) -> Result<Record> {
    let mut r = Reader(payload);
    let kind = r.u8()?;
    let (key, ingested, first) = (r.u64()?, r.u64()?, r.u32()?);
    let obs = r.frames()?;
    let (actions, inputs, rewards) = (r.floats()?, r.floats()?, r.floats()?);
    let n = rewards.len();
    let whole = |len: usize| n == 0 || len.is_multiple_of(n);
    if !(whole(obs.len()) && whole(actions.len()) && whole(inputs.len())) || (n == 0 && !obs.is_empty()) {
        bail!("its steps have uneven lengths");
    }
    let steps = Steps { first, obs, actions, inputs, rewards };
    let record = match kind {
        1 => Record::Part { key, ingested, steps },
        2 => {
            let (len, last) = (r.u32()?, r.frames()?);
            let (terminated, truncated) = (r.u8()? != 0, r.u8()? != 0);
            Record::End { key, ingested, steps, len, last, terminated, truncated }
        }
        k => bail!("unknown record kind {k}"),
    };
    if !r.0.is_empty() {
        bail!("{} bytes after its end", r.0.len());
    }
    Ok(record)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("reswm-replay-log-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    /// Steps first..first+n with o_t = [t, -t], a_t = u_t = t/10, r_t = t.
    fn steps(first: u32, n: u32) -> Steps {
        let ts = first..first + n;
        Steps {
            first,
            obs: Frames::F32(ts.clone().flat_map(|t| [t as f32, -(t as f32)]).collect()),
            actions: ts.clone().map(|t| t as f32 / 10.0).collect(),
            inputs: ts.clone().map(|t| t as f32 / 10.0).collect(),
            rewards: ts.map(|t| t as f32).collect(),
        }
    }

    fn obs(t: u32) -> Frames {
        Frames::F32(vec![t as f32, -(t as f32)])
    }

    fn end(key: u64, first: u32, n: u32, len: u32) -> Record {
        Record::End {
            key,
            ingested: 0,
            steps: steps(first, n),
            len,
            last: obs(len),
            terminated: true,
            truncated: false,
        }
    }

    #[test]
    fn parts_and_ends_come_back_as_the_episodes_they_were() {
        let d = dir("roundtrip");
        let (mut log, loaded) = ReplayLog::open(&d, 1_000_000).unwrap();
        assert!(loaded.episodes.is_empty());
        // Episode 1 in two parts and an end; episode 2 whole; episode 3 left open (its
        // server dies); episode 4 closed mid-way: its end keeps 4 of the 6 steps parts hold.
        log.append(&Record::Part { key: 1, ingested: 3, steps: steps(0, 3) }).unwrap();
        log.append(&Record::Part { key: 3, ingested: 4, steps: steps(0, 5) }).unwrap();
        log.append(&Record::Part { key: 1, ingested: 6, steps: steps(3, 3) }).unwrap();
        log.append(&end(2, 0, 4, 4)).unwrap();
        log.append(&end(1, 6, 2, 8)).unwrap();
        log.append(&Record::Part { key: 4, ingested: 20, steps: steps(0, 6) }).unwrap();
        log.append(&Record::End {
            key: 4,
            ingested: 21,
            steps: steps(6, 0),
            len: 4,
            last: obs(4),
            terminated: false,
            truncated: true,
        })
        .unwrap();
        drop(log);
        let (_, loaded) = ReplayLog::open(&d, 1_000_000).unwrap();
        assert_eq!(loaded.ingested, 21);
        assert!(loaded.dropped.is_empty(), "{:?}", loaded.dropped);
        let lens: Vec<usize> = loaded.episodes.iter().map(Episode::len).collect();
        assert_eq!(lens, vec![4, 8, 4, 4]);
        let one = &loaded.episodes[1];
        assert_eq!(one.obs, Frames::F32((0..=8).flat_map(|t| [t as f32, -(t as f32)]).collect()));
        assert_eq!(one.rewards, (0..8).map(|t| t as f32).collect::<Vec<_>>());
        assert!(one.terminated && !one.truncated);
        // The open one: 5 steps flushed, o_5 never came, so 4 transitions, truncated.
        let open = &loaded.episodes[3];
        assert_eq!((open.len(), open.truncated, open.obs.len()), (4, true, 10));
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_torn_tail_and_a_corrupt_record_are_dropped_and_reported() {
        let d = dir("torn");
        let (mut log, _) = ReplayLog::open(&d, 1_000_000).unwrap();
        log.append(&end(1, 0, 3, 3)).unwrap();
        log.append(&end(2, 0, 5, 5)).unwrap();
        drop(log);
        let seg = segment_path(&d, 1);
        let whole = std::fs::read(&seg).unwrap();
        // A write torn halfway through the second record.
        std::fs::write(&seg, &whole[..whole.len() - 7]).unwrap();
        let (log, loaded) = ReplayLog::open(&d, 1_000_000).unwrap();
        drop(log);
        assert_eq!(loaded.episodes.len(), 1);
        assert!(loaded.dropped[0].contains("torn record"), "{:?}", loaded.dropped);
        // The torn bytes were cut off: a second start finds nothing to report.
        let (_, again) = ReplayLog::open(&d, 1_000_000).unwrap();
        assert!(again.dropped.is_empty() && again.episodes.len() == 1);
        // One flipped bit in a payload: its checksum fails; the record is not loaded.
        let mut bytes = std::fs::read(&seg).unwrap();
        bytes[20] ^= 1;
        std::fs::write(&seg, &bytes).unwrap();
        let (_, flipped) = ReplayLog::open(&d, 1_000_000).unwrap();
        assert!(flipped.episodes.is_empty());
        assert!(flipped.dropped[0].contains("checksum"), "{:?}", flipped.dropped);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn old_segments_go_once_newer_ones_hold_the_capacity() {
        let d = dir("evict");
        // Each start opens a new segment: four starts, 10 steps each, capacity 25.
        for k in 0..4 {
            let (mut log, _) = ReplayLog::open(&d, 25).unwrap();
            log.append(&end(k, 0, 10, 10)).unwrap();
        }
        let (_, loaded) = ReplayLog::open(&d, 25).unwrap();
        let mut left = segment_numbers(&d).unwrap();
        left.sort_unstable();
        // Segments 2-4 hold 30 >= 25 steps, so segment 1 went; 5 is the new, empty one.
        assert_eq!(left, vec![2, 3, 4, 5]);
        assert_eq!(loaded.episodes.len(), 3);
        std::fs::remove_dir_all(&d).unwrap();
    }
}
