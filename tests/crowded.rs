//! A crowded scene (1,000 actors within 60 m of the agent) is refused by name with its actor
//! count, instead of aborting the process when its actor pairs are allocated.

use lanegcn::config::{Config, ModelConfig};
use lanegcn::data::toy::toy_scenario;
use lanegcn::model::lanegcn::{check_scene_size, MAX_SCENE_A2A_PAIRS};
use lanegcn::train::{train, TrainOptions};

fn crowded(n: usize, cfg: &ModelConfig) -> lanegcn::data::Scenario {
    let mut s = toy_scenario(1, n, 3, 4, cfg);
    // Actors on a spiral within 60 m of the agent: every pair within the 100 m A2A radius.
    for i in 0..n {
        let (r, a) = (60.0 * (i as f32 / n as f32).sqrt(), i as f32 * 2.4);
        s.ctrs[2 * i] = r * a.cos();
        s.ctrs[2 * i + 1] = r * a.sin();
    }
    s
}

#[test]
fn a_crowded_scene_is_refused_naming_it_and_its_actors() {
    let cfg = Config {
        model: ModelConfig::tiny(),
        ..Default::default()
    };
    let big = crowded(1000, &cfg.model);
    let e = format!("{:#}", check_scene_size(&big, &cfg.model).unwrap_err());
    assert!(e.contains(&big.id) && e.contains("1000 actors"), "{e}");
    assert!(e.contains(&MAX_SCENE_A2A_PAIRS.to_string()), "{e}");
    // Ordinary scenes pass.
    check_scene_size(&crowded(100, &cfg.model), &cfg.model).unwrap();
    // Training refuses it before sizing anything by it.
    let mut set: Vec<_> = (0..3)
        .map(|i| toy_scenario(10 + i, 3, 3, 4, &cfg.model))
        .collect();
    set.push(big);
    let dir = std::env::temp_dir().join(format!("lanegcn-crowded-{}", std::process::id()));
    let o = TrainOptions {
        batch_size: 2,
        out: dir.clone(),
        ..Default::default()
    };
    let mut be = lanegcn::backend::cpu::CpuBackend::<f32>::new();
    let e = format!("{:#}", train(&mut be, &cfg, &o, &set, None).unwrap_err());
    assert!(e.contains("1000 actors"), "{e}");
    assert!(!dir.exists(), "nothing written for a refused run");
}
