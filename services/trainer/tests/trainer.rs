//! The service end to end on loopback: started in-process on port 0, health-checked before use.
//! Datasets here are tiny: a manifest, placeholder session files and their feature-cache
//! entries made from `capsule_train::synthetic` (the trainer reads valid cache entries instead
//! of decoding the session files), so a training takes seconds.
#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::time::Duration;

use capsule_model::{BundleMeta, NetConfig, Normalization, Variant, Weights};
use capsule_proto::v1;
use capsule_proto::v1::trainer_client::TrainerClient;
use capsule_service::ServerHandle;
use capsule_train::TrainConfig;
use capsule_train::features::{CacheKey, cache_path, encode};
use tonic::Code;
use tonic::transport::Channel;
use tonic_health::pb::HealthCheckRequest;
use tonic_health::pb::health_check_response::ServingStatus;
use tonic_health::pb::health_client::HealthClient;

struct Server {
    _handle: ServerHandle,
    client: TrainerClient<Channel>,
}

async fn start(registry: &Path, data_root: &Path) -> Server {
    let config = capsule_trainer_service::Config::for_tests(registry.to_path_buf(), data_root.to_path_buf());
    let handle = capsule_trainer_service::serve(config, std::future::pending()).await.unwrap();
    let channel = Channel::from_shared(format!("http://{}", handle.local_addr())).unwrap().connect().await.unwrap();
    let mut health = HealthClient::new(channel.clone());
    let service = "capsule.v1.Trainer".to_string();
    let status = health.check(HealthCheckRequest { service }).await.unwrap().into_inner().status;
    assert_eq!(status, ServingStatus::Serving as i32);
    Server { _handle: handle, client: TrainerClient::new(channel) }
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("capsule-trainer-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A dataset of synthetic sessions (train, validation) whose features sit in the cache.
fn synthetic_dataset(root: &Path, name: &str, keyframes: usize) -> PathBuf {
    let dir = root.join(name);
    std::fs::create_dir_all(&dir).unwrap();
    let features = TrainConfig::new(Variant::Fusion).feature_config();
    let cache = dir.join(".feature-cache");
    let sessions =
        [("s0_c0_t2.mcap", "train", 0, 11), ("s1_c0_t3.mcap", "train", 1, 12), ("s3_c0_t2.mcap", "validation", 3, 13)];
    let mut entries = Vec::new();
    for (file, split, stomach, seed) in sessions {
        let path = dir.join(file);
        std::fs::write(&path, b"placeholder: the features of this session are in the cache").unwrap();
        let session =
            capsule_train::synthetic::session(file, keyframes, features.flow_width, features.flow_height, seed);
        let key = CacheKey::of(&path, &features).unwrap();
        let cached = cache_path(&cache, file);
        std::fs::create_dir_all(&cache).unwrap();
        std::fs::write(cached, encode(&session, &key)).unwrap();
        entries
            .push(serde_json::json!({"file": file, "split": split, "stomach": stomach, "camera": 0, "trajectory": 2}));
    }
    let manifest =
        serde_json::json!({"generator": "trainer service test", "split_rule": "by stomach", "sessions": entries});
    std::fs::write(dir.join("manifest.json"), serde_json::to_vec_pretty(&manifest).unwrap()).unwrap();
    dir
}

fn request(dataset: &str) -> v1::TrainRequest {
    v1::TrainRequest {
        dataset_dir: dataset.into(),
        variant: v1::ModelVariant::Fusion as i32,
        max_epochs: Some(1),
        batch_size: Some(4),
        window: Some(4),
        seed: Some(3),
        ..Default::default()
    }
}

/// Reads a Train stream to its end: the reports, and the final status if it failed.
async fn drain(mut stream: tonic::Streaming<v1::TrainProgress>) -> (Vec<v1::TrainProgress>, Option<tonic::Status>) {
    let mut out = Vec::new();
    loop {
        match stream.message().await {
            Ok(Some(m)) => out.push(m),
            Ok(None) => return (out, None),
            Err(s) => return (out, Some(s)),
        }
    }
}

#[tokio::test]
async fn invalid_requests_name_what_is_wrong() {
    let root = temp_dir("invalid");
    let registry = root.join("models");
    synthetic_dataset(&root, "data", 12);
    let mut s = start(&registry, &root).await;

    let cases: Vec<(v1::TrainRequest, &str)> = vec![
        (v1::TrainRequest { batch_size: Some(0), ..request("data") }, "batch_size"),
        (v1::TrainRequest { learning_rate: Some(-1.0), ..request("data") }, "learning_rate"),
        (v1::TrainRequest { dropout: Some(1.5), ..request("data") }, "dropout"),
        (v1::TrainRequest { variant: 9, ..request("data") }, "variant"),
        (request(""), "dataset_dir is empty"),
        (request("missing"), "cannot be opened"),
        (request("../data"), "must not contain `..`"),
        (request("/"), "outside the trainer's data root"),
        (request("models"), "no manifest.json"),
    ];
    std::fs::create_dir_all(&registry).unwrap();
    for (req, needle) in cases {
        let e = s.client.train(req).await.unwrap_err();
        assert_eq!(e.code(), Code::InvalidArgument, "{}", e.message());
        assert!(e.message().contains(needle), "{needle:?} not in {:?}", e.message());
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_model_transfer_holds_its_place_until_it_ends() {
    let root = temp_dir("get-cap");
    let registry = root.join("models");
    let weights = Weights::random(NetConfig::default_for(Variant::Fusion), Normalization::default(), 5).unwrap();
    capsule_model::write_bundle(&registry, &weights, BundleMeta::default()).unwrap();
    // Small chunks and one transfer at a time: a client that reads one chunk and stops holds
    // the place (its transfer waits on the stream's buffer).
    let config = capsule_trainer_service::Config {
        chunk_bytes: 1024,
        max_concurrent_get_model: 1,
        ..capsule_trainer_service::Config::for_tests(registry.clone(), root.clone())
    };
    let handle = capsule_trainer_service::serve(config, std::future::pending()).await.unwrap();
    let channel = Channel::from_shared(format!("http://{}", handle.local_addr())).unwrap().connect().await.unwrap();
    let mut client = TrainerClient::new(channel);
    let mut slow = client.get_model(v1::GetModelRequest { version: String::new() }).await.unwrap().into_inner();
    assert!(slow.message().await.unwrap().is_some());
    let e = client.get_model(v1::GetModelRequest { version: String::new() }).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("--max-concurrent-get-model"), "{}", e.message());
    // The slow client goes away: its place comes back.
    drop(slow);
    let mut answered = false;
    for _ in 0..200 {
        if let Ok(r) = client.get_model(v1::GetModelRequest { version: String::new() }).await {
            let mut stream = r.into_inner();
            while stream.message().await.unwrap().is_some() {}
            answered = true;
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(25)).await;
    }
    assert!(answered, "the abandoned transfer kept its place");
    handle.shutdown_and_wait().await.unwrap();
}

#[tokio::test]
async fn registry_lists_and_streams_bundles() {
    let root = temp_dir("registry");
    let registry = root.join("models");
    let mut s = start(&registry, &root).await;
    assert!(s.client.list_models(v1::ListModelsRequest {}).await.unwrap().into_inner().models.is_empty());
    let e = s.client.get_model(v1::GetModelRequest { version: String::new() }).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);

    let weights = Weights::random(NetConfig::default_for(Variant::Fusion), Normalization::default(), 5).unwrap();
    let info =
        capsule_model::write_bundle(&registry, &weights, BundleMeta { beta: 0.5, ..Default::default() }).unwrap();
    std::fs::create_dir_all(registry.join("broken")).unwrap();
    std::fs::write(registry.join("broken/manifest.json"), b"{").unwrap();

    let models = s.client.list_models(v1::ListModelsRequest {}).await.unwrap().into_inner().models;
    assert_eq!(models.len(), 1, "the broken bundle is not listed");
    assert_eq!(models[0].version, info.version);
    assert_eq!(models[0].variant, v1::ModelVariant::Fusion as i32);
    assert_eq!(models[0].beta, 0.5);

    for version in [String::new(), info.version.clone()] {
        let mut stream = s.client.get_model(v1::GetModelRequest { version }).await.unwrap().into_inner();
        let mut files: std::collections::BTreeMap<String, Vec<u8>> = Default::default();
        let mut first = true;
        let mut finished = std::collections::BTreeSet::new();
        while let Some(chunk) = stream.message().await.unwrap() {
            assert_eq!(chunk.info.is_some(), first, "only the first chunk carries the info");
            if first {
                assert_eq!(chunk.info.as_ref().unwrap().version, info.version);
            }
            first = false;
            let file = files.entry(chunk.file_name.clone()).or_default();
            assert_eq!(chunk.offset, file.len() as u64, "chunks arrive in order");
            file.extend_from_slice(&chunk.data);
            if chunk.last {
                finished.insert(chunk.file_name.clone());
            }
        }
        assert_eq!(files.keys().collect::<Vec<_>>(), vec!["fusion.onnx", "magnetic.onnx", "manifest.json"]);
        assert_eq!(finished.len(), 3);
        for (name, bytes) in &files {
            assert_eq!(bytes, &std::fs::read(info.dir.join(name)).unwrap(), "{name} arrives byte for byte");
        }
    }
    let e = s.client.get_model(v1::GetModelRequest { version: "fusion-19700101-00000000".into() }).await.unwrap_err();
    assert_eq!(e.code(), Code::NotFound);
    assert!(e.message().contains(&info.version), "{}", e.message());
}

#[tokio::test]
async fn trains_publishes_and_refuses_a_second_training() {
    let root = temp_dir("train");
    let registry = root.join("models");
    synthetic_dataset(&root, "data", 40);
    let mut s = start(&registry, &root).await;

    // A long training holds the slot; a second one is refused while it runs.
    let long = v1::TrainRequest { max_epochs: Some(1000), patience: Some(1000), ..request("data") };
    let mut first = s.client.train(long).await.unwrap().into_inner();
    // The first report proves the training is running (the slot is taken before the call returns).
    let report = tokio::time::timeout(Duration::from_secs(120), first.message()).await.unwrap().unwrap().unwrap();
    assert!(report.progress.is_some());
    let e = s.client.train(request("data")).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{}", e.message());
    assert!(e.message().contains("one at a time"), "{}", e.message());
    // Dropping the stream cancels the training and frees the slot.
    drop(first);
    let mut freed = None;
    for _ in 0..600 {
        match s.client.train(request("data")).await {
            Ok(stream) => {
                freed = Some(stream.into_inner());
                break;
            }
            Err(e) if e.code() == Code::ResourceExhausted => tokio::time::sleep(Duration::from_millis(100)).await,
            Err(e) => panic!("unexpected {e:?}"),
        }
    }
    let (reports, status) = drain(freed.expect("the slot was freed after the client went away")).await;
    assert!(status.is_none(), "{status:?}");
    let epochs = reports.iter().filter(|r| matches!(r.progress, Some(v1::train_progress::Progress::Epoch(_)))).count();
    assert_eq!(epochs, 1);
    let Some(v1::train_progress::Progress::Finished(info)) = reports.last().and_then(|r| r.progress.clone()) else {
        panic!("the stream ends with `finished`: {reports:?}")
    };
    assert!(info.onnx_sha256.len() == 64 && info.size_bytes > 0, "{info:?}");
    let models = s.client.list_models(v1::ListModelsRequest {}).await.unwrap().into_inner().models;
    assert!(models.iter().any(|m| m.version == info.version), "{models:?}");
    // The published bundle loads in the runtime the fusion service uses.
    let model = capsule_model::Model::load(&registry.join(&info.version)).unwrap();
    assert_eq!(model.variant(), Variant::Fusion);
}
