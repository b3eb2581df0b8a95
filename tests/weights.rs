//! Weight files: round trip, config inference, and every load error.

mod common;

use std::collections::HashMap;

use posecast::config::ModelConfig;
use posecast::weights::{expected_tensors, WeightError};
use posecast::ModelWeights;
use safetensors::tensor::{Dtype, TensorView};

fn paper_random() -> ModelWeights {
    ModelWeights::random(&ModelConfig::paper(10, 25), 7)
}

/// Re-serialise `w` with one tensor replaced (or removed, with `None`).
fn with_tensor(w: &ModelWeights, name: &str, replacement: Option<(Dtype, Vec<usize>, Vec<u8>)>) -> Vec<u8> {
    let tensors = w.named_tensors();
    let mut owned: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> =
        tensors.into_iter().map(|(n, s, v)| (n, Dtype::F32, s, bytemuck::cast_slice::<f32, u8>(v).to_vec())).collect();
    owned.retain(|t| t.0 != name);
    if let Some((d, s, b)) = replacement {
        owned.push((name.to_string(), d, s, b));
    }
    let views: Vec<(String, TensorView)> =
        owned.iter().map(|(n, d, s, b)| (n.clone(), TensorView::new(*d, s.clone(), b).unwrap())).collect();
    let meta: HashMap<String, String> = w.config_metadata().into_iter().collect();
    safetensors::serialize(views, Some(meta)).unwrap()
}

/// The weights' tensors as written by another tool: only the given metadata, if any.
fn serialize_plain(w: &ModelWeights, meta: Option<HashMap<String, String>>) -> Vec<u8> {
    let tensors = w.named_tensors();
    let views: Vec<(String, TensorView)> =
        tensors.iter().map(|(n, s, v)| (n.clone(), TensorView::new(Dtype::F32, s.clone(), bytemuck::cast_slice(v)).unwrap())).collect();
    safetensors::serialize(views, meta).unwrap()
}

#[test]
fn round_trip_keeps_every_tensor_and_the_config() {
    let w = paper_random();
    let bytes = w.to_safetensors(123).unwrap();
    let back = ModelWeights::from_bytes(&bytes).unwrap();
    assert_eq!(back.config, w.config);
    for ((n1, s1, v1), (n2, s2, v2)) in w.named_tensors().iter().zip(back.named_tensors().iter()) {
        assert_eq!((n1, s1), (n2, s2));
        assert_eq!(v1, v2, "{n1}");
    }
    // The reference names, and num_batches_tracked for PyTorch's strict loading.
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let names: Vec<String> = st.names().into_iter().map(str::to_string).collect();
    assert!(names.contains(&"gcbs.11.gc2.att".to_string()));
    assert!(names.contains(&"temporal_inception_mod.convolutions.4.conv.weight".to_string()));
    assert_eq!(st.tensor("gcbs.3.bn2.num_batches_tracked").unwrap().dtype(), Dtype::I64);
    assert_eq!(names.len(), expected_tensors(&w.config).len() + 25);
}

#[test]
fn save_and_load_from_disk() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.safetensors");
    let w = ModelWeights::random(&ModelConfig::paper(10, 10), 3);
    w.save(&p, 0).unwrap();
    let back = ModelWeights::load(&p).unwrap();
    assert_eq!(back.config.output_n, 10);
    assert_eq!(back.final_weight, w.final_weight);
    let err = ModelWeights::load(&dir.path().join("absent.safetensors")).unwrap_err();
    assert!(matches!(err, WeightError::Io { .. }), "{err}");
}

#[test]
fn config_is_inferred_from_shapes_without_metadata() {
    let w = paper_random();
    let bytes = serialize_plain(&w, None);
    let back = ModelWeights::from_bytes(&bytes).unwrap();
    assert_eq!((back.config.input_n, back.config.output_n, back.config.nodes, back.config.blocks), (10, 25, 66, 12));
    assert_eq!(back.config.features(), 223);
}

#[test]
fn other_tim_variants_need_only_metadata() {
    let mut c = ModelConfig::paper(15, 10);
    c.banks.push(posecast::config::TimBank { observed_frames: 15, filters: 4, kernel_size: 9 });
    c.blocks = 2;
    let w = ModelWeights::random(&c, 1);
    let back = ModelWeights::from_bytes(&w.to_safetensors(0).unwrap()).unwrap();
    assert_eq!(back.config.banks, c.banks);
    assert_eq!(back.config.features(), 223 + 4 * 7);
    assert_eq!(back.config.input_n, 15);
}

#[test]
fn missing_tensor_is_named() {
    let w = paper_random();
    let bytes = with_tensor(&w, "gcbs.5.bn1.running_var", None);
    let err = ModelWeights::from_bytes(&bytes).unwrap_err();
    assert_eq!(err.to_string(), "tensor `gcbs.5.bn1.running_var` is missing");
}

#[test]
fn wrong_shape_is_named() {
    let w = paper_random();
    let bytes = with_tensor(&w, "gcbs.2.gc1.bias", Some((Dtype::F32, vec![222], vec![0; 222 * 4])));
    let err = ModelWeights::from_bytes(&bytes).unwrap_err().to_string();
    assert!(err.contains("gcbs.2.gc1.bias") && err.contains("[222]") && err.contains("[223]"), "{err}");
}

#[test]
fn wrong_dtype_is_named() {
    let w = paper_random();
    let bytes = with_tensor(&w, "final.bias", Some((Dtype::F64, vec![35], vec![0; 35 * 8])));
    let err = ModelWeights::from_bytes(&bytes).unwrap_err().to_string();
    assert!(err.contains("final.bias") && err.contains("F64"), "{err}");
}

#[test]
fn nan_and_infinity_are_rejected() {
    let w = paper_random();
    for bad in [f32::NAN, f32::INFINITY] {
        let mut v = vec![0.5f32; 66 * 223];
        v[100] = bad;
        let bytes = with_tensor(&w, "bn1.running_mean", Some((Dtype::F32, vec![66 * 223], bytemuck::cast_slice(&v).to_vec())));
        let err = ModelWeights::from_bytes(&bytes).unwrap_err().to_string();
        assert!(err.contains("bn1.running_mean") && err.contains("index 100"), "{err}");
    }
}

#[test]
fn unexpected_tensor_is_rejected() {
    let w = paper_random();
    let bytes = with_tensor(&w, "decoder.weight", Some((Dtype::F32, vec![2], vec![0; 8])));
    let err = ModelWeights::from_bytes(&bytes).unwrap_err().to_string();
    assert!(err.contains("decoder.weight"), "{err}");
}

#[test]
fn truncated_and_foreign_files_are_errors_not_panics() {
    let bytes = paper_random().to_safetensors(0).unwrap();
    for cut in [0, 4, 8, 100, bytes.len() / 2, bytes.len() - 1] {
        let err = ModelWeights::from_bytes(&bytes[..cut]).unwrap_err();
        assert!(matches!(err, WeightError::Format(_)), "cut {cut}: {err}");
    }
    let err = ModelWeights::from_bytes(b"PK\x03\x04 this is a zip file, not safetensors").unwrap_err();
    assert!(matches!(err, WeightError::Format(_)), "{err}");
    // A valid safetensors file of some other model.
    let data = vec![0u8; 16];
    let views = vec![("encoder.weight".to_string(), TensorView::new(Dtype::F32, vec![4], &data).unwrap())];
    let foreign = safetensors::serialize(views, None).unwrap();
    let err = ModelWeights::from_bytes(&foreign).unwrap_err().to_string();
    assert!(err.contains("temporal_inception_mod.convolutions.0.conv.weight") && err.contains("missing"), "{err}");
}

#[test]
fn bad_metadata_is_reported() {
    let w = paper_random();
    let meta = HashMap::from([("input_n".to_string(), "ten".to_string())]);
    let bytes = serialize_plain(&w, Some(meta));
    let err = ModelWeights::from_bytes(&bytes).unwrap_err().to_string();
    assert!(err.contains("input_n") && err.contains("ten"), "{err}");
}

/// The files under `weights/` are what the model card says they are, and they forecast: on
/// the standard walking, eating and smoking windows each beats repeating the last pose at every
/// horizon (a broken export or a diverged run would not).
#[test]
fn shipped_weights_carry_their_card_and_beat_zero_velocity() {
    use posecast::baseline::ZeroVelocity;
    use posecast::data::Protocol;
    use posecast::eval::evaluate_on;
    use posecast::forecast::Layout;
    use posecast::CpuBackend;

    // Each model scored on its own joints; zero-velocity on the same ones.
    for (name, output_n, joints) in
        [("tim-h36m-10-25", 25, None), ("tim-h36m-10-10", 10, None), ("tim-h36m17-10-25", 25, Some(Layout::H36m17))]
    {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("weights/{name}.safetensors"));
        let w = ModelWeights::load(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        assert_eq!((w.config.name.as_str(), w.config.input_n, w.config.output_n), (name, 10, output_n));
        let meta = |k: &str| w.metadata.get(k).map(String::as_str).unwrap_or_default();
        assert!(meta("licence").contains("non-commercial"), "{name}: licence {:?}", meta("licence"));
        assert!(meta("dataset").starts_with("Human3.6M"), "{name}");
        let samples: u64 = meta("samples_seen").parse().unwrap_or(0);
        assert!(samples >= 100_000, "{name}: samples_seen {samples}");

        let Some(sh) = common::shared() else { continue };
        let actions = ["walking", "eating", "smoking"];
        let data = sh.join("data/h36m");
        let ours = evaluate_on(&CpuBackend::new(&w), &data, Protocol::Standard, &actions, joints).unwrap();
        let zero = evaluate_on(&ZeroVelocity::new(10, output_n), &data, Protocol::Standard, &actions, joints).unwrap();
        assert_eq!((ours.scored, zero.scored), (if joints.is_some() { ("h36m-17", "h36m-17") } else { ("h36m-32", "h36m-32") }), "{name}");
        assert_eq!(ours.horizons_ms, zero.horizons_ms);
        for a in actions {
            let (o, z) = (ours.action(a).unwrap(), zero.action(a).unwrap());
            for ((ms, o), z) in ours.horizons_ms.iter().zip(&o).zip(&z) {
                assert!(o < z, "{name} {a} at {ms} ms: {o:.2} mm, zero-velocity {z:.2} mm");
            }
        }
    }
}

/// A safetensors file's header (tensor entries and `__metadata__`) and its data section.
fn split_file(bytes: &[u8]) -> (serde_json::Map<String, serde_json::Value>, &[u8]) {
    let n = u64::from_le_bytes(bytes[..8].try_into().unwrap()) as usize;
    let header: serde_json::Value = serde_json::from_slice(&bytes[8..8 + n]).unwrap();
    (header.as_object().unwrap().clone(), &bytes[8 + n..])
}

/// The parameter tree writes the shipped files back as they are: every tensor's name, dtype,
/// shape and offset, and the whole data section, to the byte; the metadata as read, plus the
/// two keys the export has written since the first files were made (the skeleton and the TIM
/// layout, both from the config) where a file lacks them. safetensors writes `__metadata__` in hash order, so the
/// header's bytes are compared as JSON.
#[test]
fn shipped_weights_write_back_to_the_same_tensors_and_metadata() {
    use posecast::weights::{batchnorm_layers, NUM_BATCHES_TRACKED};

    for (name, skeleton) in [("tim-h36m-10-25", "h36m"), ("tim-h36m-10-10", "h36m"), ("tim-h36m17-10-25", "h36m-17")] {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("weights/{name}.safetensors"));
        let original = std::fs::read(&path).unwrap();
        let w = ModelWeights::from_bytes(&original).unwrap();
        let st = safetensors::SafeTensors::deserialize(&original).unwrap();
        let tracked = st.tensor(&format!("{}.{NUM_BATCHES_TRACKED}", batchnorm_layers(&w.config)[0])).unwrap();
        let tracked = i64::from_le_bytes(tracked.data().try_into().unwrap());
        assert!(tracked > 0, "{name}");
        let written = w.to_safetensors(tracked).unwrap();

        let (mut header, data) = split_file(&original);
        let (mut header_back, data_back) = split_file(&written);
        assert!(data == data_back, "{name}: the data sections differ");
        let meta = header.remove("__metadata__").unwrap();
        let mut meta_back = header_back.remove("__metadata__").unwrap();
        assert_eq!(header, header_back, "{name}: tensor entries");
        assert_eq!(header.len(), 209, "{name}");
        // A file exported before those keys existed lacks them; a newer one (the clean
        // 10 -> 25 file) has them, and then they are compared like the rest.
        for (key, value) in [("skeleton", skeleton), ("tim_layout", "5-10")] {
            assert_eq!(meta_back.get(key), Some(&value.into()), "{name}: {key} written");
            if meta.get(key).is_none() {
                meta_back.as_object_mut().unwrap().remove(key);
            }
        }
        assert_eq!(meta, meta_back, "{name}: metadata");
        // And the written file loads into the same model.
        let again = ModelWeights::from_bytes(&written).unwrap();
        assert_eq!(again.config, w.config, "{name}");
        assert_eq!(again.named_tensors(), w.named_tensors(), "{name}");
    }
}

/// The tree's names are the authors' `state_dict` names: the reference model file, saved from
/// `model.state_dict()` by their code, holds exactly the tensors our export writes, with the
/// same shapes, and loads.
#[test]
fn tensor_names_are_the_reference_state_dict() {
    let Some(sh) = common::shared() else { return };
    for (file, output_n) in [("model_seed1_in10_out25", 25), ("model_seed2_in10_out10", 10)] {
        let bytes = std::fs::read(sh.join(format!("testvectors/{file}.safetensors"))).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let mut reference: Vec<(String, Vec<usize>)> = st.tensors().into_iter().map(|(n, t)| (n, t.shape().to_vec())).collect();
        reference.sort();
        let w = ModelWeights::from_bytes(&bytes).unwrap();
        assert_eq!(w.config, ModelConfig { name: w.config.name.clone(), ..ModelConfig::paper(10, output_n) });
        let ours_file = w.to_safetensors(0).unwrap();
        let ours_st = safetensors::SafeTensors::deserialize(&ours_file).unwrap();
        let mut ours: Vec<(String, Vec<usize>)> = ours_st.tensors().into_iter().map(|(n, t)| (n, t.shape().to_vec())).collect();
        ours.sort();
        assert_eq!(ours, reference, "{file}");
        // The weights alone (no num_batches_tracked) are the tree's specs, in its order.
        let specs = expected_tensors(&w.config);
        let mut weights_only: Vec<_> = reference.into_iter().filter(|(n, _)| !n.ends_with(".num_batches_tracked")).collect();
        let mut sorted_specs = specs.clone();
        sorted_specs.sort();
        weights_only.sort();
        assert_eq!(sorted_specs, weights_only, "{file}");
        let exported: Vec<(String, Vec<usize>)> = w.named_tensors().into_iter().map(|(n, s, _)| (n, s)).collect();
        assert_eq!(exported, specs, "{file}");
    }
}
