//! Datasets as MCAP files: compact trajectories, labels on their own channel, generating
//! settings as metadata, and a JSON trace channel that Foxglove plots.
//!
//! Channels: `/episodes` (one message per episode; see the codec for the layout), `/labels`
//! (ground-truth subgoals and switch flags, evaluation only), `/trace` (JSON, one message per step
//! of the first few episodes). Each episode is one message, so episode boundaries are explicit;
//! its log time is the episode's start on a 10 Hz clock, so episodes follow each other on a
//! timeline. A metadata record `tempo.dataset` holds the generating `env` and `data` sections, seed,
//! ε, tasks and episode count.

use super::codec::{self, CONTINUOUS_EPISODE_ENCODING, EPISODE_ENCODING, LABEL_ENCODING};
use super::{Dataset, DatasetMeta, FORMAT_VERSION, Kind};
use crate::config::{Fields, Keys};
use crate::env::tasks::{self, parse_task};
use crate::env::{EnvConfig, LayoutStats, Rules, Trajectory};
use anyhow::{Context, Result, anyhow, bail, ensure};
use mcap::records::{MessageHeader, Metadata, Record};
use std::collections::BTreeMap;
use std::io::BufWriter;
use std::path::Path;

const METADATA_NAME: &str = "tempo.dataset";
const STEP_NS: u64 = 100_000_000;
const TRACE_SCHEMA: &str = r#"{"title":"tempo.TraceStep","type":"object","properties":{
"episode":{"type":"integer"},"t":{"type":"integer"},"task":{"type":"string"},
"row":{"type":"integer"},"col":{"type":"integer"},"action":{"type":"integer"},
"subgoal":{"type":"integer"},"switch":{"type":"boolean"}}}"#;
/// The same with the ant's torso position (m) and heading (rad).
const ANT_TRACE_SCHEMA: &str = r#"{"title":"tempo.TraceStep","type":"object","properties":{
"episode":{"type":"integer"},"t":{"type":"integer"},"task":{"type":"string"},
"row":{"type":"integer"},"col":{"type":"integer"},"subgoal":{"type":"integer"},
"switch":{"type":"boolean"},"x":{"type":"number"},"y":{"type":"number"},
"z":{"type":"number"},"yaw":{"type":"number"}}}"#;

/// Writes `dataset` to `path` (never overwriting an existing file), with per-step JSON traces of
/// its first `trace_episodes` episodes. The file appears only once complete.
pub fn write_mcap(path: &Path, dataset: &Dataset, trace_episodes: usize) -> Result<()> {
    write_atomically(path, |w| write_to(w, dataset, trace_episodes))
}

/// Runs `write` on a `.partial` file beside `path` and renames it into place when it succeeds;
/// refuses to overwrite an existing `path`. A failed write (a full disk) removes the partial file.
fn write_atomically(
    path: &Path,
    write: impl FnOnce(BufWriter<std::fs::File>) -> Result<()>,
) -> Result<()> {
    ensure!(
        !path.exists(),
        "{} already exists: refusing to overwrite it",
        path.display()
    );
    let partial = path.with_extension("mcap.partial");
    crate::fsio::write_via(path, &partial, |partial| {
        let file = std::fs::File::create(partial)
            .with_context(|| format!("cannot create {}", partial.display()))?;
        write(BufWriter::new(file)).with_context(|| format!("writing {}", partial.display()))
    })
}

fn write_to<W: std::io::Write + std::io::Seek>(w: W, d: &Dataset, trace: usize) -> Result<()> {
    let mut out = mcap::WriteOptions::new()
        .library(concat!("tempo ", env!("CARGO_PKG_VERSION")))
        .create(w)?;
    out.write_metadata(&Metadata {
        name: METADATA_NAME.into(),
        metadata: metadata_of(d),
    })?;
    let no_meta = BTreeMap::new();
    let layout = |s: &str| BTreeMap::from([("layout".to_string(), s.to_string())]);
    let rules = d.meta.env.rules();
    let continuous = matches!(rules.action_space(), crate::env::ActionSpace::Continuous(_));
    let episodes = if continuous {
        out.add_channel(0, "/episodes", CONTINUOUS_EPISODE_ENCODING, &layout(
            "u32 index, u16 task, u8 outcome (0 success, 1 wrong colour, 2 truncated, 2+k failure \
             kind k), u16 L, u16 n_cells, n_cells x u8 cell codes (0 empty, 1+c colour c, 1+O+w \
             wall w), (L+1) x u16 torso cell (row-major), u16 A, L x A f32 controls (MuJoCo's \
             actuator order), u16 S, (L+1) x S f32 ant state (x y z, quaternion w x y z, 8 hinge \
             angles, linear and angular velocity, 8 hinge velocities); little-endian",
        ))?
    } else {
        out.add_channel(0, "/episodes", EPISODE_ENCODING, &layout(
            "u32 index, u16 task, u8 outcome (0 success, 1 wrong colour, 2 truncated), u16 L, \
             u16 n_cells, n_cells x u8 cell codes (0 empty, 1+c colour c, 1+O+w wall w), \
             (L+1) x u16 agent cell (row-major), L x u8 action (0 up, 1 right, 2 down, 3 left); little-endian",
        ))?
    };
    let labels = out.add_channel(
        0,
        "/labels",
        LABEL_ENCODING,
        &layout("u32 index, u16 L, L x u8 subgoal label, L x u8 switch flag; little-endian"),
    )?;
    let trace_schema = if continuous {
        ANT_TRACE_SCHEMA
    } else {
        TRACE_SCHEMA
    };
    let schema = out.add_schema("tempo.TraceStep", "jsonschema", trace_schema.as_bytes())?;
    let traces = out.add_channel(schema, "/trace", "json", &no_meta)?;
    let g = d.meta.env.grid as u16;
    let kinds = rules.failure_kinds();
    let episode_span = (d.meta.env.max_steps as u64 + 1) * STEP_NS;
    let mut sequence = 0u32;
    let mut header = |channel_id: u16, log_time: u64| {
        sequence += 1;
        MessageHeader {
            channel_id,
            sequence,
            log_time,
            publish_time: log_time,
        }
    };
    for (i, t) in d.trajectories.iter().enumerate() {
        let start = i as u64 * episode_span;
        out.write_to_known_channel(
            &header(episodes, start),
            &codec::encode_episode(i as u32, t, kinds),
        )?;
        out.write_to_known_channel(&header(labels, start), &codec::encode_labels(i as u32, t))?;
        if i < trace {
            let task = tasks::format_task(&d.meta.tasks[t.task as usize]);
            let state_dim = t.states.len() / t.positions.len();
            for (step, &pos) in t.positions.iter().enumerate() {
                let mut json = serde_json::json!({
                    "episode": i, "t": step, "task": task,
                    "row": pos / g, "col": pos % g,
                    "action": t.actions.get(step), "subgoal": t.subgoals.get(step),
                    "switch": t.switches.get(step),
                });
                if state_dim > 0 {
                    let s = crate::env::ant::AntState::from_flat(
                        &t.states[step * state_dim..(step + 1) * state_dim],
                    );
                    let yaw = crate::env::ant::gait::yaw(s.orientation);
                    json["x"] = s.position[0].into();
                    json["y"] = s.position[1].into();
                    json["z"] = s.position[2].into();
                    json["yaw"] = yaw.into();
                }
                let time = start + step as u64 * STEP_NS;
                out.write_to_known_channel(&header(traces, time), json.to_string().as_bytes())?;
            }
        }
    }
    out.finish()?;
    Ok(())
}

fn metadata_of(d: &Dataset) -> BTreeMap<String, String> {
    let m = &d.meta;
    let tasks: Vec<String> = m.tasks.iter().map(|t| tasks::format_task(t)).collect();
    BTreeMap::from([
        ("format_version".into(), FORMAT_VERSION.to_string()),
        ("kind".into(), m.kind.label().into()),
        // `{:?}` prints the shortest text that parses back to the same f64.
        ("epsilon".into(), format!("{:?}", m.epsilon)),
        ("seed".into(), m.seed.to_string()),
        ("env".into(), env_text(&m.env)),
        ("tasks".into(), tasks.join(",")),
        ("episodes".into(), d.trajectories.len().to_string()),
        ("layouts_accepted".into(), m.layouts.accepted.to_string()),
        ("layouts_blocked".into(), m.layouts.blocked.to_string()),
        ("layouts_too_long".into(), m.layouts.too_long.to_string()),
        ("config".into(), m.config_toml.clone()),
    ])
}

/// The environment's section as the file keeps it: without the keys at their `since` value, so
/// that keys added to `env` later leave a dataset's bytes alone (they read back at that value).
fn env_text(env: &EnvConfig) -> String {
    let mut value = env.to_value();
    if let Some(table) = value.as_table_mut() {
        crate::config::remove_since_values(table, EnvConfig::KEYS);
    }
    toml::to_string(&value).expect("EnvConfig serialises")
}

/// Reads a dataset written by [`write_mcap`]. A truncated or corrupt file is an error naming
/// the file and what is wrong, never a panic: every byte is checked against the file's CRCs
/// ([`verify_crcs`]) before any of it is parsed.
pub fn read_mcap(path: &Path) -> Result<Dataset> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    verify_crcs(&bytes)
        .and_then(|()| read_bytes(&bytes))
        .with_context(|| format!("{} is not a valid tempo dataset", path.display()))
}

/// The leading and trailing magic of an MCAP file.
const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";
/// The footer record: opcode, length, summary start, summary offset start, summary CRC.
const FOOTER_LEN: usize = 1 + 8 + 8 + 8 + 4;
/// The data-end record: opcode, length, data section CRC.
const DATA_END_LEN: usize = 1 + 8 + 4;

/// Checks the two CRC-32s that together cover every byte of an MCAP file as tempo writes it
/// (the mcap crate computes both): the data-end record's, over everything before it (leading
/// magic, header, chunks, metadata), and the footer's, over the summary section and the footer's
/// own fields. With the opcodes, lengths and magic checked here too, any single-bit flip is
/// refused before parsing, so a damaged length can neither be believed nor make the mcap crate
/// allocate without bound, and a damaged field that carries no CRC of its own (metadata,
/// message headers) cannot be read back silently.
fn verify_crcs(bytes: &[u8]) -> Result<()> {
    let n = bytes.len();
    ensure!(
        n >= 2 * MAGIC.len() + DATA_END_LEN + FOOTER_LEN
            && bytes.starts_with(MAGIC)
            && bytes.ends_with(MAGIC),
        "not a complete MCAP file ({n} bytes, magic missing at the start or end: truncated?)"
    );
    let u64_at = |at: usize| u64::from_le_bytes(bytes[at..at + 8].try_into().expect("8 bytes"));
    let u32_at = |at: usize| u32::from_le_bytes(bytes[at..at + 4].try_into().expect("4 bytes"));
    let footer = n - MAGIC.len() - FOOTER_LEN;
    ensure!(
        bytes[footer] == mcap::records::op::FOOTER && u64_at(footer + 1) == 20,
        "no footer record before the trailing magic (truncated or damaged file)"
    );
    let summary_start = u64_at(footer + 9);
    // The summary section starts right after the data-end record, or is empty (start 0).
    let after_data_end = match summary_start {
        0 => footer,
        s if s >= (MAGIC.len() + DATA_END_LEN) as u64 && s <= footer as u64 => s as usize,
        s => bail!("the footer's summary start {s} lies outside the file's {n} bytes"),
    };
    let data_end = after_data_end - DATA_END_LEN;
    ensure!(
        bytes[data_end] == mcap::records::op::DATA_END && u64_at(data_end + 1) == 4,
        "no data-end record before the summary section (damaged file)"
    );
    let (saved, computed) = (u32_at(data_end + 9), crc32fast::hash(&bytes[..data_end]));
    ensure!(
        saved == computed,
        "data section CRC mismatch (stored {saved:08x}, computed {computed:08x}): the file is damaged"
    );
    let (saved, computed) = (
        u32_at(footer + 25),
        crc32fast::hash(&bytes[after_data_end..footer + 25]),
    );
    ensure!(
        saved == computed,
        "summary CRC mismatch (stored {saved:08x}, computed {computed:08x}): the file is damaged"
    );
    Ok(())
}

fn read_bytes(bytes: &[u8]) -> Result<Dataset> {
    let records = mcap::read::ChunkFlattener::new_with_options(
        bytes,
        mcap::read::Options::ValidateChunkCrcs.into(),
    )?;
    let mut topics = BTreeMap::new();
    let mut meta: Option<DatasetMeta> = None;
    let mut rules: Option<std::sync::Arc<dyn Rules>> = None;
    let mut episodes: Vec<Option<Trajectory>> = Vec::new();
    let mut labels: Vec<Option<(Vec<u8>, Vec<bool>)>> = Vec::new();
    let mut saw_footer = false;
    for record in records {
        match record.context("the MCAP record stream is damaged (truncated or corrupt file?)")? {
            Record::Metadata(m) if m.name == METADATA_NAME => {
                let parsed = parse_metadata(&m.metadata).context("bad `tempo.dataset` metadata")?;
                episodes = vec![None; parsed.1];
                labels = vec![None; parsed.1];
                rules = Some(parsed.0.env.rules());
                meta = Some(parsed.0);
            }
            Record::Channel(c) => {
                topics.insert(c.id, (c.topic, c.message_encoding));
            }
            Record::Message { header, data } => {
                let (topic, encoding) = topics
                    .get(&header.channel_id)
                    .ok_or_else(|| anyhow!("message on unknown channel {}", header.channel_id))?;
                let Some(rules) = &rules else {
                    bail!("messages before the `tempo.dataset` metadata")
                };
                match topic.as_str() {
                    "/episodes" => {
                        let (i, t) = codec::decode_episode(&data, rules.failure_kinds(), encoding)
                            .map_err(|e| anyhow!("episode message {}: {e}", header.sequence))?;
                        *slot(&mut episodes, i)? = Some(t);
                    }
                    "/labels" => {
                        let (i, s, w) = codec::decode_labels(&data)
                            .map_err(|e| anyhow!("label message {}: {e}", header.sequence))?;
                        *slot(&mut labels, i)? = Some((s, w));
                    }
                    _ => {}
                }
            }
            Record::Footer(_) => saw_footer = true,
            _ => {}
        }
    }
    ensure!(saw_footer, "the file has no footer: it was truncated");
    let meta = meta.ok_or_else(|| anyhow!("no `{METADATA_NAME}` metadata record"))?;
    let rules = meta.env.rules();
    let mut trajectories = Vec::with_capacity(episodes.len());
    for (i, (e, l)) in episodes.into_iter().zip(labels).enumerate() {
        let mut t = e.ok_or_else(|| anyhow!("episode {i} is missing"))?;
        let (subgoals, switches) = l.ok_or_else(|| anyhow!("labels of episode {i} are missing"))?;
        t.subgoals = subgoals;
        t.switches = switches;
        check(&meta, rules.as_ref(), &t).map_err(|e| anyhow!("episode {i}: {e}"))?;
        trajectories.push(t);
    }
    Ok(Dataset { meta, trajectories })
}

fn slot<T>(v: &mut [Option<T>], index: u32) -> Result<&mut Option<T>> {
    let n = v.len();
    let s = v.get_mut(index as usize).ok_or_else(|| {
        anyhow!("episode index {index} beyond the {n} episodes the metadata lists")
    })?;
    ensure!(s.is_none(), "episode {index} appears twice");
    Ok(s)
}

/// Checks that a decoded trajectory fits the dataset's environment and tasks.
fn check(meta: &DatasetMeta, rules: &dyn Rules, t: &Trajectory) -> Result<(), String> {
    if t.task as usize >= meta.tasks.len() {
        return Err(format!(
            "task index {} of {} tasks",
            t.task,
            meta.tasks.len()
        ));
    }
    rules.check(t)?;
    if t.subgoals.len() != t.len() || t.switches.len() != t.len() {
        return Err(format!(
            "{} actions but {} labels",
            t.len(),
            t.subgoals.len()
        ));
    }
    Ok(())
}

fn parse_metadata(m: &BTreeMap<String, String>) -> Result<(DatasetMeta, usize)> {
    let get = |k: &str| m.get(k).ok_or_else(|| anyhow!("key `{k}` is missing"));
    let num = |k: &str| -> Result<u64> {
        get(k)?
            .parse()
            .map_err(|_| anyhow!("key `{k}` is not a number"))
    };
    let version = num("format_version")?;
    if version != FORMAT_VERSION as u64 {
        bail!("format version {version}, this tempo reads version {FORMAT_VERSION}");
    }
    let kind = get("kind")?;
    let kind = Kind::from_label(kind).ok_or_else(|| anyhow!("unknown dataset kind `{kind}`"))?;
    let env: EnvConfig = toml::from_str(get("env")?).context("key `env`")?;
    let tasks = get("tasks")?
        .split(',')
        .map(parse_task)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| anyhow!("key `tasks`: {e}"))?;
    let meta = DatasetMeta {
        kind,
        epsilon: get("epsilon")?
            .parse()
            .map_err(|_| anyhow!("key `epsilon` is not a number"))?,
        seed: num("seed")?,
        env,
        tasks,
        config_toml: get("config")?.clone(),
        layouts: LayoutStats {
            accepted: num("layouts_accepted")?,
            blocked: num("layouts_blocked")?,
            too_long: num("layouts_too_long")?,
        },
    };
    Ok((meta, num("episodes")? as usize))
}

/// Writes JSON messages on one topic (`rows`: log time in ns and the message) as an MCAP file
/// Foxglove opens, never overwriting; used for β/z traces of trained models.
pub fn write_json_trace(path: &Path, topic: &str, rows: &[(u64, serde_json::Value)]) -> Result<()> {
    write_atomically(path, |w| {
        let mut out = mcap::WriteOptions::new()
            .library(concat!("tempo ", env!("CARGO_PKG_VERSION")))
            .create(w)?;
        let channel = out.add_channel(0, topic, "json", &BTreeMap::new())?;
        for (i, (time, value)) in rows.iter().enumerate() {
            let header = MessageHeader {
                channel_id: channel,
                sequence: i as u32,
                log_time: *time,
                publish_time: *time,
            };
            out.write_to_known_channel(&header, value.to_string().as_bytes())?;
        }
        out.finish()?;
        Ok(())
    })
}

/// The JSON messages on `topic` of an MCAP file, in file order; `None` when the file has no
/// channel of that name (e.g. a dataset file).
pub fn read_json_trace(path: &Path, topic: &str) -> Result<Option<Vec<serde_json::Value>>> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    verify_crcs(&bytes).with_context(|| format!("{} is not a valid MCAP file", path.display()))?;
    let records = mcap::read::ChunkFlattener::new_with_options(
        &bytes,
        mcap::read::Options::ValidateChunkCrcs.into(),
    )
    .with_context(|| format!("{} is not an MCAP file", path.display()))?;
    let (mut channel, mut rows) = (None, Vec::new());
    for record in records {
        match record.with_context(|| format!("{}: damaged MCAP record stream", path.display()))? {
            Record::Channel(c) if c.topic == topic => channel = Some(c.id),
            Record::Message { header, data } if Some(header.channel_id) == channel => {
                rows.push(serde_json::from_slice(&data).with_context(|| {
                    format!(
                        "{}: message {} is not JSON",
                        path.display(),
                        header.sequence
                    )
                })?);
            }
            _ => {}
        }
    }
    Ok(channel.map(|_| rows))
}

#[cfg(test)]
mod tests {
    use super::write_atomically;
    use std::io::Write;

    #[test]
    fn a_failed_write_leaves_no_partial_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("D.mcap");
        let err = write_atomically(&path, |mut w| {
            w.write_all(b"half a file")?;
            w.flush()?;
            anyhow::bail!("No space left on device")
        })
        .unwrap_err();
        assert!(format!("{err:#}").contains("D.mcap.partial"), "{err:#}");
        assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none());
    }
}
