//! The embedded demo model (crate `cvrecon-demo`) seen through the converter: its config is the
//! one the converter infers from the authors' checkpoint, and its parameter count is the state
//! dict's.

mod common;

use cvrecon_model::model::StorageDtype;
use cvrecon_tools::plan::{plan, ElementClass, EntryRole};

#[test]
fn demo_model_has_the_state_dict_parameter_count() {
    let model = cvrecon_demo::seeded_model(cvrecon_demo::DEFAULT_MODEL_SEED, StorageDtype::F16)
        .unwrap_or_else(|e| panic!("{e}"));
    let config = model.config();
    // docs/design.md §1: 6,899,036 float parameters in the state dict (BNs as weight + bias).
    let float_params: usize = plan(config)
        .iter()
        .filter(|e| e.role == EntryRole::Parameter)
        .filter(|e| e.element == ElementClass::Float)
        .map(|e| e.numel())
        .sum();
    assert_eq!(float_params, 6_899_036);
    println!(
        "state-dict float parameters {float_params}, stored elements (BNs folded) {}",
        model.parameter_count()
    );
}

#[test]
fn demo_config_matches_the_case_a_checkpoint() {
    let path = require_case_a!();
    let ckpt = cvrecon_tools::Checkpoint::open(&path).unwrap_or_else(|e| panic!("{e}"));
    let inferred =
        cvrecon_tools::infer_config(&ckpt, StorageDtype::F16).unwrap_or_else(|e| panic!("{e}"));
    let mut ours = cvrecon_demo::demo_config(0, StorageDtype::F16);
    ours.provenance = inferred.provenance.clone();
    assert_eq!(ours, inferred);
}
