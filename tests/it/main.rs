//! Every integration test in one binary, so the dependency tree is linked once instead
//! of once per test file. Each module is one former test file; run one with
//! `cargo test --test it <module>::` (e.g. `cargo test --test it model_parity:: -- --nocapture`).

#[macro_use]
mod common;
mod server_harness;

mod admission;
mod bf16_agreement;
mod big_exports;
mod build_fetch;
mod cli_bench;
mod cli_calibrate;
mod cli_detect;
mod cli_errors;
mod cli_infer;
mod detector;
mod detector_service;
mod docs_links;
mod eval_metrics;
mod expiry_memory;
mod graph_mapper;
mod group_commit;
mod hardening;
mod layering;
mod model_fast;
mod model_identity;
mod model_parity;
mod pth_reader;
mod replicas;
mod server_api;
mod server_bad_input;
mod server_concurrency;
mod server_errors;
mod server_openapi;
mod server_parity;
mod server_store;
mod slow_clients;
mod store_damage;
mod store_durability;
mod store_postgres;
mod store_postgres_damage;
mod viewer_chromium;
mod viewer_routes;
mod viewer_scale;
mod viewer_token;
