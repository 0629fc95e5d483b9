//! `calibrate` on the fixture video with the tiny fixture weights (needs ../shared): the
//! curves agree with the reference metrics at the fixture's thresholds, the reported best
//! thresholds are the curves' argmax, and the PNG is written.

use crate::common;

use msg_server::cli::calibrate::{run, CalibrateArgs, PLOT_SIZE};
use msg_server::model::embedder::Mode;
use msg_server::model::spec::ModelSpec;
use serde_json::Value;

const VIDEO: &str = "41069025";

fn read_json(p: &std::path::Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

/// Points of `curve` as `(threshold, metric)`.
fn points(curve: &Value, metric: &str) -> Vec<(f64, f64)> {
    curve["points"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["threshold"].as_f64().unwrap(), p[metric].as_f64().unwrap()))
        .collect()
}

fn first_argmax(pts: &[(f64, f64)]) -> (f64, f64) {
    pts.iter().copied().fold(pts[0], |best, p| if p.1 > best.1 { p } else { best })
}

/// The metric at the point whose threshold equals `t` as f32 (as the mapper compares it).
fn at(pts: &[(f64, f64)], t: f64) -> f64 {
    pts.iter().find(|p| p.0 as f32 == t as f32).unwrap_or_else(|| panic!("no point at threshold {t} in {pts:?}")).1
}

#[test]
fn calibrate_sweeps_both_thresholds_on_the_fixture() {
    let shared = require_shared!();
    let fx = shared.join("fixtures/reference").join(VIDEO);
    let reference = read_json(&fx.join("expected/run.json"));
    let (pp_t, obj_t) = (reference["pp_threshold"].as_f64().unwrap(), reference["object_threshold"].as_f64().unwrap());
    let dataset = tempfile::tempdir().unwrap();
    std::os::unix::fs::symlink(shared.join("data/arkitscenes-minival").join(VIDEO), dataset.path().join(VIDEO))
        .unwrap();
    let out = tempfile::tempdir().unwrap();
    // Grids around the reference thresholds, which fall on their third point.
    let grid = |t: f64| format!("{}:{}:0.1", t - 0.2, t + 0.2).parse().unwrap();
    run(CalibrateArgs {
        dataset: dataset.path().to_path_buf(),
        model: ModelSpec::local(Mode::Aomsg, &fx.join("dinov2-tiny"), Some(&fx.join("aomsg-tiny/aomsg-tiny.pth")))
            .into(),
        detections: None,
        pp_thresholds: grid(pp_t),
        object_thresholds: grid(obj_t),
        batch: 8,
        out: out.path().to_path_buf(),
    })
    .unwrap();

    let c = read_json(&out.path().join("calibration.json"));
    assert_eq!(c["videos"], serde_json::json!([VIDEO]));
    let pp = points(&c["pp_curve"], "pp_iou");
    let po = points(&c["object_curve"], "po_iou");
    assert_eq!((pp.len(), po.len()), (5, 5));

    let want = &reference["metrics"];
    let pp_at = at(&pp, pp_t);
    let po_at = at(&po, obj_t);
    assert!(
        (pp_at - want["pp_iou"].as_f64().unwrap()).abs() <= 1e-3,
        "PP IoU at {pp_t}: {pp_at} vs {}",
        want["pp_iou"]
    );
    assert!(
        (po_at - want["po_iou"].as_f64().unwrap()).abs() <= 1e-3,
        "PO IoU at {obj_t}: {po_at} vs {}",
        want["po_iou"]
    );

    let best = &c["best"];
    assert_eq!((best["pp_threshold"].as_f64().unwrap(), best["pp_iou"].as_f64().unwrap()), first_argmax(&pp));
    assert_eq!((best["object_threshold"].as_f64().unwrap(), best["po_iou"].as_f64().unwrap()), first_argmax(&po));
    // The sweep is not flat: the thresholds matter on this video.
    assert!(pp.iter().any(|p| p.1 != pp[0].1) && po.iter().any(|p| p.1 != po[0].1), "flat curves: {pp:?} {po:?}");

    let png = image::open(out.path().join("calibration.png")).expect("calibration.png decodes");
    assert_eq!((png.width(), png.height()), PLOT_SIZE);
}
