//! `msg-server store check`: every stored session restored on its own, as the server would
//! at start, and the damaged ones reported; with `--export ID FILE` what is readable of one
//! session is written as JSON, and with `--drop-damaged` the damaged sessions are removed so
//! the rest is kept in a clean store.
//!
//! Prints one JSON report on stdout (`{"store", "sessions": [{"id", "state", "frames",
//! "damage"?, "log_damage"?}], "damaged", ...}`; `log_damage`: records behind a readable
//! snapshot that cannot be read, in a session that is still served, `ok`); exit status 0
//! when nothing is damaged (or everything
//! damaged was dropped), 2 when damaged sessions remain, 1 on an error (the store cannot be
//! opened: then the one `error:` line says why). Run it with the server stopped: the
//! embedded store's file is locked by a running server, and `--drop-damaged` of a shared
//! PostgreSQL store deletes sessions whatever replica holds them.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde_json::{json, Value};

use crate::graph::mapper::Mapper;
use crate::graph::scene_graph::GraphExport;
use crate::store::postgres::{LeaseOptions, PostgresStore};
use crate::store::redb_store::RedbStore;
use crate::store::{check_sessions, SessionCheck, SessionStore};

#[derive(clap::Args, Debug)]
pub struct StoreArgs {
    #[command(subcommand)]
    pub command: StoreCommand,
}

#[derive(clap::Subcommand, Debug)]
pub enum StoreCommand {
    /// Restore every stored session on its own and report the damaged ones (exit status 2
    /// if any); optionally export one session's readable data or drop the damaged ones.
    Check(CheckArgs),
}

#[derive(clap::Args, Debug)]
pub struct CheckArgs {
    /// The embedded store's folder, as for `serve --data-dir` (holds `sessions.redb`).
    #[arg(long, env = "MSG_DATA_DIR", default_value = "./data")]
    pub data_dir: PathBuf,
    /// A PostgreSQL store instead, as for `serve --store postgres://USER@HOST:PORT/DB`.
    #[arg(long, env = "MSG_STORE", hide_env_values = true)]
    pub store: Option<String>,
    /// Write what is readable of session ID (damaged or not) to FILE as JSON: its settings,
    /// every frame record that decodes, and the graph of the frames before the first
    /// unreadable one (node-link, as `GET /v1/sessions/{id}/graph`).
    #[arg(long, num_args = 2, value_names = ["ID", "FILE"])]
    pub export: Option<Vec<String>>,
    /// Remove the damaged sessions and keep the rest. The embedded store is rebuilt into a
    /// new `sessions.redb` from the sessions that restore, and the damaged file is kept
    /// beside it as `sessions.redb.damaged-<unix ms>`; in PostgreSQL the damaged sessions'
    /// rows are deleted. (No environment twin: a destructive switch is typed each time.)
    #[arg(long)]
    pub drop_damaged: bool,
}

enum Opened {
    Redb(RedbStore),
    Postgres(PostgresStore),
}

impl Opened {
    fn store(&self) -> &dyn SessionStore {
        match self {
            Opened::Redb(s) => s,
            Opened::Postgres(s) => s,
        }
    }
}

/// Runs the check; Ok(true) when damaged sessions remain (exit status 2).
pub fn run(args: StoreArgs) -> Result<bool> {
    let StoreCommand::Check(args) = args.command;
    let (opened, shown) = match &args.store {
        Some(url) => {
            let store = PostgresStore::connect(
                url,
                LeaseOptions { owner_url: "msg-server-store-check".into(), ttl: std::time::Duration::from_secs(10) },
            )
            .context("--store")?;
            let shown = store.shown().to_string();
            (Opened::Postgres(store), shown)
        }
        None => {
            let store = RedbStore::open_existing(&args.data_dir)
                .with_context(|| format!("--data-dir {}", args.data_dir.display()))?;
            let shown = store.path().display().to_string();
            (Opened::Redb(store), shown)
        }
    };
    let checks = check_sessions(opened.store()).context("reading the store")?;
    let damaged: Vec<&SessionCheck> = checks.iter().filter(|c| c.damage.is_some()).collect();
    let mut report = json!({
        "store": shown,
        "sessions": checks.iter().map(check_json).collect::<Vec<_>>(),
        "damaged": damaged.len(),
    });
    if let Some(export) = &args.export {
        let (id, file) = (&export[0], Path::new(&export[1]));
        let out = export_session(opened.store(), id, checks.iter().find(|c| &c.id == id))?;
        std::fs::write(file, serde_json::to_vec_pretty(&out)?)
            .with_context(|| format!("--export {}", file.display()))?;
        report["exported"] = json!({"id": id, "file": file.display().to_string(), "frames": out["frames"].as_array().map_or(0, Vec::len)});
    }
    let mut remaining = damaged.len();
    if args.drop_damaged && !damaged.is_empty() {
        match opened {
            Opened::Redb(store) => {
                drop(store);
                let rebuilt = RedbStore::rebuild_without_damaged(&args.data_dir).context("--drop-damaged")?;
                remaining = 0;
                report["dropped"] = json!(rebuilt.dropped);
                report["kept"] = json!(rebuilt.kept.len());
                report["damaged_file"] = json!(rebuilt.old_file.display().to_string());
            }
            Opened::Postgres(store) => {
                let mut dropped = Vec::new();
                for c in &damaged {
                    if store.purge(&c.id).with_context(|| format!("dropping session {:?}", c.id))? {
                        dropped.push(c.id.clone());
                    }
                }
                remaining = damaged.len() - dropped.len();
                report["dropped"] = json!(dropped);
            }
        }
    }
    println!("{}", serde_json::to_string_pretty(&report)?);
    if remaining > 0 {
        eprintln!(
            "{remaining} damaged session(s): `--export ID FILE` writes what is readable of one, `--drop-damaged` removes them and keeps the rest"
        );
    }
    Ok(remaining > 0)
}

fn check_json(c: &SessionCheck) -> Value {
    let mut v = json!({"id": c.id, "state": if c.damage.is_some() { "damaged" } else { "ok" }, "frames": c.frames});
    if let Some(d) = &c.log_damage {
        v["log_damage"] = json!(d);
    }
    if let Some(d) = &c.damage {
        v["damage"] = json!(d);
        if let Some(raw) = crate::store::keys::raw_key_of(&c.id) {
            v["key_hex"] = json!(hex::encode(raw));
        }
    }
    v
}

/// Everything readable of session `id` as JSON (see `--export`).
fn export_session(store: &dyn SessionStore, id: &str, check: Option<&SessionCheck>) -> Result<Value> {
    let salvage = store
        .salvage(id)
        .with_context(|| format!("--export {id}"))?
        .with_context(|| format!("--export: no session {id:?} is stored"))?;
    let mut frames = Vec::new();
    let mut unreadable = Vec::new();
    for (seq, frame) in &salvage.frames {
        match frame {
            Ok(f) => frames.push(json!({"seq": seq, "frame": f})),
            Err(e) => unreadable.push(json!({"seq": seq, "error": e})),
        }
    }
    let mut out = json!({
        "id": id,
        "state": if check.is_some_and(|c| c.damage.is_none()) { "ok" } else { "damaged" },
        "damage": check.and_then(|c| c.damage.clone()),
        "frames_recorded": salvage.frames_recorded,
        "last_active_ms": salvage.last_active_ms,
    });
    match &salvage.meta {
        Ok(meta) => {
            let settings: Value = serde_json::from_str(&meta.settings).unwrap_or_else(|_| json!(meta.settings));
            out["meta"] = json!({"id": meta.id, "mapper": meta.mapper, "settings": settings, "created_at_ms": meta.created_at_ms});
            // The graph of the frames before the first gap or unreadable one.
            let mut mapper = Mapper::new(meta.mapper);
            let mut replayed = 0u64;
            for (seq, frame) in &salvage.frames {
                let Ok(frame) = frame else { break };
                if *seq != replayed || mapper.update(frame.clone()).is_err() {
                    break;
                }
                replayed += 1;
            }
            let mut graph = Vec::new();
            GraphExport::of(&mapper).write_node_link(&mut graph)?;
            out["replayed_frames"] = json!(replayed);
            out["graph"] = serde_json::from_slice(&graph)?;
        }
        Err(e) => out["meta_error"] = json!(e),
    }
    out["frames"] = json!(frames);
    out["unreadable_frames"] = json!(unreadable);
    Ok(out)
}
