//! Replay on disk: every stored episode, and every `replay.flush_every` steps of an
//! episode still open, appended to segment files (`seg-<n>.log`, one new segment per
//! start, rolled at 64 MiB). Each record is framed by a marker, its length and a CRC32 of
//! its payload, so a torn write at a file's end (a `kill -9`, a full disk) is detected and
//! dropped, never loaded as data, and reading resumes at the next marker after a corrupt
//! record in a file's middle.
//!
//! uint8 frames are compressed with zstd (`replay.zstd_level`, 0: raw): rendered frames
//! have large flat regions, and the log would otherwise be as large as replay in memory.
//!
//! A write that fails (a full disk, a read-only folder) is cut back off the file, so that
//! the next record follows the last whole one; where even that fails, the next write
//! opens a new segment.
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
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use super::{Carried, Episode, Frames};

/// A segment is closed and a new one begun past this size.
const SEGMENT_BYTES: u64 = 64 << 20;
/// No record is larger (a 10 000-step 256x256x3 episode is under 2 GiB).
const MAX_RECORD: u32 = 1 << 31;
/// Starts every record: where reading resumes after a corrupt one.
const MARKER: [u8; 4] = *b"RWL1";
/// Marker, length, checksum.
const HEADER: usize = 12;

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
/// An episode's first record (its steps start at 0) holds what a chunk carried, if any.
pub enum Record {
    /// Steps of an open episode.
    Part { key: u64, ingested: u64, steps: Steps, carried: Option<Carried> },
    /// The episode's last steps (those no part holds), its length (it may be shorter
    /// than what the parts hold: a session that closes keeps only complete transitions),
    /// and its final observation `o_len`.
    End {
        key: u64,
        ingested: u64,
        steps: Steps,
        len: u32,
        last: Frames,
        terminated: bool,
        truncated: bool,
        carried: Option<Carried>,
    },
}

/// The append side, owned by the acting thread.
pub struct ReplayLog {
    dir: PathBuf,
    /// The segment being appended to; none after a fault left it unusable.
    file: Option<File>,
    segment: u64,
    /// Bytes of whole records in `file`.
    written: u64,
    /// Segments on disk, oldest first, with the transitions their records hold.
    segments: VecDeque<(u64, u64)>,
    capacity: u64,
    zstd_level: i32,
}

/// What reloading found.
pub struct Loaded {
    /// Oldest first.
    pub episodes: Vec<Episode>,
    /// The largest env-step count any record was written at.
    pub ingested: u64,
    /// What was dropped, and why (a torn tail, a corrupt record, an unreadable segment).
    pub dropped: Vec<String>,
    /// Why no segment could be opened for appending (a read-only folder); appends try again.
    pub write_error: Option<String>,
}

impl ReplayLog {
    /// Reads `dir`'s segments, then opens a new segment for appending. Fails only where
    /// the folder cannot be listed; a segment that cannot be read, or a folder that cannot
    /// be written to, is reported in [`Loaded`] and the rest goes on.
    pub fn open(dir: &Path, capacity: u64, zstd_level: i32) -> Result<(ReplayLog, Loaded)> {
        let created =
            std::fs::create_dir_all(dir).with_context(|| format!("creating the replay folder {}", dir.display()));
        let mut assembler = Assembler::default();
        let mut segments = VecDeque::new();
        let mut numbers = match created {
            Ok(()) => segment_numbers(dir)?,
            Err(_) if !dir.exists() => vec![],
            Err(e) => return Err(e),
        };
        numbers.sort_unstable();
        for &n in &numbers {
            match read_segment(&segment_path(dir, n), &mut assembler, true) {
                Ok(steps) => segments.push_back((n, steps)),
                Err(e) => assembler.dropped.push(format!("{e:#}")),
            }
        }
        let mut loaded = assembler.finish();
        let segment = numbers.last().copied().unwrap_or(0);
        let mut log =
            ReplayLog { dir: dir.to_path_buf(), file: None, segment, written: 0, segments, capacity, zstd_level };
        loaded.write_error = log.roll().err().map(|e| format!("{e:#}"));
        Ok((log, loaded))
    }

    /// The episodes in `dir`, read without writing anything there (no torn tail is cut,
    /// no segment opened): for tools that look at a run's replay.
    pub fn read(dir: &Path) -> Result<Loaded> {
        let mut numbers = segment_numbers(dir)?;
        numbers.sort_unstable();
        let mut assembler = Assembler::default();
        for n in numbers {
            if let Err(e) = read_segment(&segment_path(dir, n), &mut assembler, false) {
                assembler.dropped.push(format!("{e:#}"));
            }
        }
        Ok(assembler.finish())
    }

    /// Appends one record; the bytes reach the OS before this returns (a `kill -9` of
    /// the server loses nothing written; a power loss may lose the page cache's tail).
    pub fn append(&mut self, record: &Record) -> Result<()> {
        let framed = framed(&encode(record, self.zstd_level)?);
        if self.file.is_none() {
            self.roll()?;
        }
        let file = self.file.as_mut().expect("rolled");
        if let Err(e) = file.write_all(&framed) {
            // O_APPEND: once cut back, the next record goes where this one began.
            if file.set_len(self.written).is_err() {
                self.file = None;
            }
            return Err(e).context(format!("writing to {}", segment_path(&self.dir, self.segment).display()));
        }
        self.written += framed.len() as u64;
        let steps = match record {
            Record::Part { steps, .. } | Record::End { steps, .. } => steps.rewards.len() as u64,
        };
        self.segments.back_mut().expect("the open segment").1 += steps;
        if self.written >= SEGMENT_BYTES {
            self.file = None;
        }
        self.evict();
        Ok(())
    }

    /// Opens the next segment for appending (one no file has yet).
    fn roll(&mut self) -> Result<()> {
        let mut n = self.segment + 1;
        loop {
            let path = segment_path(&self.dir, n);
            match OpenOptions::new().create_new(true).append(true).open(&path) {
                Ok(file) => {
                    (self.file, self.segment, self.written) = (Some(file), n, 0);
                    self.segments.push_back((n, 0));
                    return Ok(());
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => n += 1,
                Err(e) => return Err(e).with_context(|| format!("creating {}", path.display())),
            }
        }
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

/// `payload` with its marker, length and checksum before it.
fn framed(payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER + payload.len());
    out.extend_from_slice(&MARKER);
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(payload).to_le_bytes());
    out.extend_from_slice(payload);
    out
}

/// Feeds a segment's good records to `assembler`. A bad record (torn, corrupt) is
/// reported and skipped up to the next good one; one at the file's end (a torn last
/// write) is also cut off the file, so that a later start does not report it again.
/// Returns the transitions its good records hold.
fn read_segment(path: &Path, assembler: &mut Assembler, repair: bool) -> Result<u64> {
    let meta = std::fs::metadata(path).with_context(|| format!("reading {}", path.display()))?;
    if !meta.is_file() {
        bail!("{} is not a regular file", path.display());
    }
    let mut bytes = Vec::with_capacity(meta.len() as usize);
    File::open(path)
        .and_then(|mut f| f.read_to_end(&mut bytes))
        .with_context(|| format!("reading {}", path.display()))?;
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    // Segments written before records had a marker: length, checksum, payload.
    let legacy = !bytes.starts_with(&MARKER) && unmarked_frame(&bytes).is_ok();
    if legacy {
        return Ok(read_legacy(&bytes, &name, assembler));
    }
    let (mut at, mut steps) = (0usize, 0u64);
    while at < bytes.len() {
        let why = match record_at(&bytes[at..], frame) {
            Ok((record, size)) => {
                steps += assembler.add(record);
                at += size;
                continue;
            }
            Err(why) => why,
        };
        let next =
            (at + 1..bytes.len()).find(|&i| bytes[i..].starts_with(&MARKER) && record_at(&bytes[i..], frame).is_ok());
        let Some(next) = next else {
            assembler.dropped.push(format!("{name}: dropped {} bytes from offset {at}: {why}", bytes.len() - at));
            if repair {
                if let Ok(f) = OpenOptions::new().write(true).open(path) {
                    let _ = f.set_len(at as u64);
                }
            }
            break;
        };
        assembler.dropped.push(format!("{name}: skipped {} bytes at offset {at}: {why}", next - at));
        at = next;
    }
    Ok(steps)
}

/// A segment of the format before the marker: records up to the first bad one.
fn read_legacy(bytes: &[u8], name: &str, assembler: &mut Assembler) -> u64 {
    let (mut at, mut steps) = (0usize, 0u64);
    while at < bytes.len() {
        let why = match record_at(&bytes[at..], unmarked_frame) {
            Ok((record, size)) => {
                steps += assembler.add(record);
                at += size;
                continue;
            }
            Err(why) => why,
        };
        assembler.dropped.push(format!("{name}: dropped {} bytes from offset {at}: {why}", bytes.len() - at));
        break;
    }
    steps
}

/// Length, checksum and payload at the start of `bytes` (a record after its marker, or
/// one of the format before it): the payload and its size with the length and checksum.
fn unmarked_frame(bytes: &[u8]) -> Result<(&[u8], usize), String> {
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

/// Reads one frame: its payload and its size with the frame, or why it is not one.
type FrameReader = fn(&[u8]) -> Result<(&[u8], usize), String>;

/// The whole record at the start of `bytes`, framed as `frame` reads it, and its size
/// with its frame.
fn record_at(bytes: &[u8], frame: FrameReader) -> Result<(Record, usize), String> {
    let (payload, size) = frame(bytes)?;
    let record = decode(payload).map_err(|e| format!("a record that does not decode ({e:#})"))?;
    Ok((record, size))
}

/// One framed record at the start of `bytes`: its payload and its size with the frame.
fn frame(bytes: &[u8]) -> Result<(&[u8], usize), String> {
    if bytes.len() < HEADER {
        return Err("a torn record header".into());
    }
    if bytes[0..4] != MARKER {
        return Err("no record marker".into());
    }
    let (payload, size) = unmarked_frame(&bytes[MARKER.len()..])?;
    Ok((payload, MARKER.len() + size))
}

/// Joins parts into episodes.
#[derive(Default)]
struct Assembler {
    open: HashMap<u64, (u64, Steps, Option<Carried>)>,
    /// Keys in the order they were first seen, for the episodes left open.
    order: Vec<u64>,
    episodes: Vec<Episode>,
    ingested: u64,
    dropped: Vec<String>,
}

impl Assembler {
    /// Takes a record; returns the transitions it holds.
    fn add(&mut self, record: Record) -> u64 {
        let (key, ingested, steps, carried) = match &record {
            Record::Part { key, ingested, steps, carried } | Record::End { key, ingested, steps, carried, .. } => {
                (*key, *ingested, steps, carried)
            }
        };
        self.ingested = self.ingested.max(ingested);
        let n = steps.rewards.len() as u64;
        let joined = match self.open.remove(&key) {
            Some((seq, mut so_far, before)) if so_far.first + so_far.rewards.len() as u32 == steps.first => {
                so_far.obs.extend(&steps.obs);
                so_far.actions.extend_from_slice(&steps.actions);
                so_far.inputs.extend_from_slice(&steps.inputs);
                so_far.rewards.extend_from_slice(&steps.rewards);
                Some((seq, so_far, before))
            }
            None if steps.first == 0 => {
                self.order.push(key);
                Some((self.order.len() as u64, steps.clone(), carried.clone()))
            }
            // Its start was in a segment deleted since (evicted): the rest is dropped too.
            _ => None,
        };
        match (record, joined) {
            (Record::Part { .. }, Some(joined)) => {
                self.open.insert(key, joined);
            }
            (Record::End { len, last, terminated, truncated, .. }, Some((_, s, carried))) => {
                if let Some(ep) = episode(s, len as usize, last, terminated, truncated, carried) {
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
        let mut open: Vec<(u64, Steps, Option<Carried>)> = self.open.into_values().collect();
        open.sort_by_key(|(seq, _, _)| *seq);
        for (_, s, carried) in open {
            let n = s.rewards.len();
            if n < 2 {
                continue;
            }
            let per = s.obs.len() / n;
            let last = frames_slice(&s.obs, (n - 1) * per, n * per);
            if let Some(ep) = episode(s, n - 1, last, false, true, carried) {
                self.episodes.push(ep);
            }
        }
        Loaded { episodes: self.episodes, ingested: self.ingested, dropped: self.dropped, write_error: None }
    }
}

/// Steps 0..len of `s` and the final observation, as an episode.
fn episode(
    s: Steps,
    len: usize,
    last: Frames,
    terminated: bool,
    truncated: bool,
    carried: Option<Carried>,
) -> Option<Episode> {
    let n = s.rewards.len();
    if len == 0 || len > n {
        return None;
    }
    let (a, u, o) = (s.actions.len() / n, s.inputs.len() / n, s.obs.len() / n);
    let mut obs = s.obs;
    obs.truncate(len * o);
    obs.extend(&last);
    let mut ep =
        Episode { obs, actions: s.actions, inputs: s.inputs, rewards: s.rewards, terminated, truncated, carried };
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

fn encode(record: &Record, zstd_level: i32) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    let (kind, key, ingested, steps, carried) = match record {
        Record::Part { key, ingested, steps, carried } => (1u8, key, ingested, steps, carried),
        Record::End { key, ingested, steps, carried, .. } => (2u8, key, ingested, steps, carried),
    };
    out.push(kind);
    out.extend_from_slice(&key.to_le_bytes());
    out.extend_from_slice(&ingested.to_le_bytes());
    out.extend_from_slice(&steps.first.to_le_bytes());
    put_frames(&mut out, &steps.obs, zstd_level)?;
    for v in [&steps.actions, &steps.inputs, &steps.rewards] {
        put_floats(&mut out, v);
    }
    if let Record::End { len, last, terminated, truncated, .. } = record {
        out.extend_from_slice(&len.to_le_bytes());
        put_frames(&mut out, last, zstd_level)?;
        out.push(*terminated as u8);
        out.push(*truncated as u8);
    }
    // Last, so that records written before it existed still decode (as carrying nothing).
    if let Some(c) = carried {
        out.push(1);
        put_frames(&mut out, &c.obs, zstd_level)?;
        put_floats(&mut out, &c.action);
        put_floats(&mut out, &c.input);
    }
    Ok(out)
}

/// Kinds of frames in a record.
const RAW_U8: u8 = 0;
const F32: u8 = 1;
const ZSTD_U8: u8 = 2;

fn put_frames(out: &mut Vec<u8>, frames: &Frames, zstd_level: i32) -> Result<()> {
    match frames {
        Frames::U8(v) if zstd_level > 0 && !v.is_empty() => {
            let packed = zstd::bulk::compress(v, zstd_level).context("compressing frames")?;
            out.push(ZSTD_U8);
            out.extend_from_slice(&(v.len() as u32).to_le_bytes());
            out.extend_from_slice(&(packed.len() as u32).to_le_bytes());
            out.extend_from_slice(&packed);
        }
        Frames::U8(v) => {
            out.push(RAW_U8);
            out.extend_from_slice(&(v.len() as u32).to_le_bytes());
            out.extend_from_slice(v);
        }
        Frames::F32(v) => {
            out.push(F32);
            put_floats(out, v);
        }
    }
    Ok(())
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
            RAW_U8 => {
                let n = self.u32()? as usize;
                Ok(Frames::U8(self.take(n)?.to_vec()))
            }
            F32 => Ok(Frames::F32(self.floats()?)),
            ZSTD_U8 => {
                let (n, packed) = (self.u32()? as usize, self.u32()? as usize);
                if n > MAX_RECORD as usize {
                    bail!("{n} frame bytes announced");
                }
                let v = zstd::bulk::decompress(self.take(packed)?, n).context("decompressing frames")?;
                if v.len() != n {
                    bail!("{} frame bytes decompressed, {n} announced", v.len());
                }
                Ok(Frames::U8(v))
            }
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
    let end = match kind {
        1 => None,
        2 => {
            let (len, last) = (r.u32()?, r.frames()?);
            Some((len, last, r.u8()? != 0, r.u8()? != 0))
        }
        k => bail!("unknown record kind {k}"),
    };
    let carried = match r.0.first() {
        None => None,
        Some(1) => {
            r.u8()?;
            Some(Carried { obs: r.frames()?, action: r.floats()?, input: r.floats()? })
        }
        Some(k) => bail!("unknown trailer {k}"),
    };
    let record = match end {
        None => Record::Part { key, ingested, steps, carried },
        Some((len, last, terminated, truncated)) => {
            Record::End { key, ingested, steps, len, last, terminated, truncated, carried }
        }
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
            carried: None,
        }
    }

    #[test]
    fn parts_and_ends_come_back_as_the_episodes_they_were() {
        let d = dir("roundtrip");
        let (mut log, loaded) = ReplayLog::open(&d, 1_000_000, 1).unwrap();
        assert!(loaded.episodes.is_empty());
        // Episode 1 in two parts and an end; episode 2 whole; episode 3 left open (its
        // server dies); episode 4 closed mid-way: its end keeps 4 of the 6 steps parts hold.
        log.append(&Record::Part { key: 1, ingested: 3, steps: steps(0, 3), carried: None }).unwrap();
        log.append(&Record::Part { key: 3, ingested: 4, steps: steps(0, 5), carried: None }).unwrap();
        log.append(&Record::Part { key: 1, ingested: 6, steps: steps(3, 3), carried: None }).unwrap();
        log.append(&end(2, 0, 4, 4)).unwrap();
        log.append(&end(1, 6, 2, 8)).unwrap();
        log.append(&Record::Part { key: 4, ingested: 20, steps: steps(0, 6), carried: None }).unwrap();
        log.append(&Record::End {
            key: 4,
            ingested: 21,
            steps: steps(6, 0),
            len: 4,
            last: obs(4),
            terminated: false,
            truncated: true,
            carried: None,
        })
        .unwrap();
        drop(log);
        let (_, loaded) = ReplayLog::open(&d, 1_000_000, 1).unwrap();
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
        let (mut log, _) = ReplayLog::open(&d, 1_000_000, 1).unwrap();
        log.append(&end(1, 0, 3, 3)).unwrap();
        log.append(&end(2, 0, 5, 5)).unwrap();
        drop(log);
        let seg = segment_path(&d, 1);
        let whole = std::fs::read(&seg).unwrap();
        // A write torn halfway through the second record.
        std::fs::write(&seg, &whole[..whole.len() - 7]).unwrap();
        let (log, loaded) = ReplayLog::open(&d, 1_000_000, 1).unwrap();
        drop(log);
        assert_eq!(loaded.episodes.len(), 1);
        assert!(loaded.dropped[0].contains("torn record"), "{:?}", loaded.dropped);
        // The torn bytes were cut off: a second start finds nothing to report.
        let (_, again) = ReplayLog::open(&d, 1_000_000, 1).unwrap();
        assert!(again.dropped.is_empty() && again.episodes.len() == 1);
        // One flipped bit in a payload: its checksum fails; the record is not loaded.
        let mut bytes = std::fs::read(&seg).unwrap();
        bytes[20] ^= 1;
        std::fs::write(&seg, &bytes).unwrap();
        let (_, flipped) = ReplayLog::open(&d, 1_000_000, 1).unwrap();
        assert!(flipped.episodes.is_empty());
        assert!(flipped.dropped[0].contains("checksum"), "{:?}", flipped.dropped);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_chunk_comes_back_with_what_it_carried_from_the_chunk_before() {
        let d = dir("carried");
        let (mut log, _) = ReplayLog::open(&d, 1_000_000, 1).unwrap();
        let carried = Some(Carried { obs: obs(9), action: vec![0.9], input: vec![0.8] });
        log.append(&Record::Part { key: 5, ingested: 3, steps: steps(0, 3), carried: carried.clone() }).unwrap();
        log.append(&end(5, 3, 1, 4)).unwrap();
        // Left open when its server died: kept up to its last complete transition, still carrying.
        log.append(&Record::Part { key: 6, ingested: 9, steps: steps(0, 3), carried: carried.clone() }).unwrap();
        drop(log);
        let (_, loaded) = ReplayLog::open(&d, 1_000_000, 1).unwrap();
        let got: Vec<_> = loaded.episodes.iter().map(|e| (e.len(), e.carried.clone())).collect();
        assert_eq!(got, vec![(4, carried.clone()), (2, carried)]);
        std::fs::remove_dir_all(&d).unwrap();
    }

    /// A log written before records had a marker still loads.
    #[test]
    fn segments_of_the_format_before_the_marker_still_load() {
        let d = dir("legacy");
        std::fs::create_dir_all(&d).unwrap();
        let mut bytes = vec![];
        for k in 1..=2 {
            let payload = encode(&end(k, 0, 3, 3), 0).unwrap();
            bytes.extend_from_slice(&(payload.len() as u32).to_le_bytes());
            bytes.extend_from_slice(&crc32fast::hash(&payload).to_le_bytes());
            bytes.extend_from_slice(&payload);
        }
        std::fs::write(segment_path(&d, 1), &bytes).unwrap();
        let (_, loaded) = ReplayLog::open(&d, 1_000_000, 1).unwrap();
        assert_eq!(loaded.episodes.len(), 2, "{:?}", loaded.dropped);
        assert!(loaded.dropped.is_empty());
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_corrupt_record_in_a_files_middle_costs_only_that_record() {
        let d = dir("middle");
        let (mut log, _) = ReplayLog::open(&d, 1_000_000, 1).unwrap();
        for k in 1..=3 {
            log.append(&end(k, 0, 4, 4)).unwrap();
        }
        drop(log);
        let seg = segment_path(&d, 1);
        let mut bytes = std::fs::read(&seg).unwrap();
        let size = bytes.len() / 3;
        bytes[size + HEADER + 5] ^= 0x10;
        std::fs::write(&seg, &bytes).unwrap();
        let (_, loaded) = ReplayLog::open(&d, 1_000_000, 1).unwrap();
        let keys: Vec<f32> = loaded.episodes.iter().map(|e| e.rewards.len() as f32).collect();
        assert_eq!(keys.len(), 2, "{:?}", loaded.dropped);
        assert_eq!(loaded.dropped.len(), 1);
        assert!(loaded.dropped[0].contains(&format!("skipped {size} bytes at offset {size}")), "{:?}", loaded.dropped);
        // Not a torn tail: the file keeps its good records after the bad one.
        assert_eq!(std::fs::read(&seg).unwrap().len(), bytes.len());
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_failed_write_is_reported_and_the_next_one_lands_after_the_last_whole_record() {
        let d = dir("fault");
        let (mut log, _) = ReplayLog::open(&d, 1_000_000, 1).unwrap();
        log.append(&end(1, 0, 3, 3)).unwrap();
        // A device that is always full, and cannot be cut back either: the next write
        // opens a new segment.
        log.file = Some(OpenOptions::new().append(true).open("/dev/full").unwrap());
        let err = log.append(&end(2, 0, 3, 3)).unwrap_err();
        assert!(format!("{err:#}").contains("No space left on device"), "{err:#}");
        log.append(&end(3, 0, 5, 5)).unwrap();
        drop(log);
        let (_, loaded) = ReplayLog::open(&d, 1_000_000, 1).unwrap();
        let lens: Vec<usize> = loaded.episodes.iter().map(Episode::len).collect();
        assert_eq!(lens, vec![3, 5]);
        assert!(loaded.dropped.is_empty(), "{:?}", loaded.dropped);
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn uint8_frames_come_back_as_they_were_raw_or_compressed() {
        // Flat regions, as rendered frames have, and noise.
        let frames: Vec<u8> =
            (0..4 * 1000).map(|i: u32| if i % 1000 < 800 { 7 } else { (i * 37 % 251) as u8 }).collect();
        let steps = Steps {
            first: 0,
            obs: Frames::U8(frames),
            actions: vec![0.5; 4],
            inputs: vec![0.5; 4],
            rewards: vec![1.0; 4],
        };
        let last = Frames::U8(vec![9; 1000]);
        // A chunk's first record, with what it carried from the chunk before.
        let carried = Some(Carried { obs: Frames::U8(vec![3; 1000]), action: vec![0.25], input: vec![-0.5] });
        let record =
            Record::End { key: 1, ingested: 4, steps, len: 4, last, terminated: true, truncated: false, carried };
        let raw = encode(&record, 0).unwrap();
        let packed = encode(&record, 1).unwrap();
        assert!(packed.len() * 3 < raw.len(), "{} vs {}", packed.len(), raw.len());
        assert_eq!(decode(&raw).unwrap(), record);
        assert_eq!(decode(&packed).unwrap(), record);
    }

    #[test]
    fn old_segments_go_once_newer_ones_hold_the_capacity() {
        let d = dir("evict");
        // Each start opens a new segment: four starts, 10 steps each, capacity 25.
        for k in 0..4 {
            let (mut log, _) = ReplayLog::open(&d, 25, 1).unwrap();
            log.append(&end(k, 0, 10, 10)).unwrap();
        }
        let (_, loaded) = ReplayLog::open(&d, 25, 1).unwrap();
        let mut left = segment_numbers(&d).unwrap();
        left.sort_unstable();
        // Segments 2-4 hold 30 >= 25 steps, so segment 1 went; 5 is the new, empty one.
        assert_eq!(left, vec![2, 3, 4, 5]);
        assert_eq!(loaded.episodes.len(), 3);
        std::fs::remove_dir_all(&d).unwrap();
    }
}
