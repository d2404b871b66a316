//! Configuration: presets, `--set` overrides, and errors that name the key.

use tempo::Config;
use tempo::config::{ConfigError, Preset};
use tempo::env::ObsEncoding;

fn set(overrides: &[&str]) -> Result<Config, ConfigError> {
    Config::resolve(
        Preset::Cpu,
        tempo::env::EnvKind::Grid,
        &overrides.iter().map(|s| s.to_string()).collect::<Vec<_>>(),
    )
}

#[test]
fn presets_are_valid_and_paper_is_the_paper() {
    for p in [Preset::Paper, Preset::Cpu, Preset::Ci] {
        Config::preset(p).validate().unwrap();
    }
    let p = Config::preset(Preset::Paper);
    assert_eq!(
        (p.env.grid, p.env.colours, p.env.walls, p.env.max_steps),
        (7, 8, 4, 100)
    );
    assert_eq!(p.base.obs, ObsEncoding::Paper);
    assert_eq!(p.data.tasks, "pretrain");
}

#[test]
fn overrides_set_typed_values() {
    let c = set(&[
        "env.grid=6",
        "data.epsilon=0",
        "base.obs=egocentric",
        "data.tasks=0-1-2-3",
    ])
    .unwrap();
    assert_eq!(c.env.grid, 6);
    assert_eq!(c.data.epsilon, 0.0);
    assert_eq!(c.base.obs, ObsEncoding::Egocentric);
    assert_eq!(c.data.tasks, "0-1-2-3");
    let c = set(&["base.obs=\"paper\"", "data.episodes_per_task = 500"]).unwrap();
    assert_eq!(c.base.obs, ObsEncoding::Paper);
    assert_eq!(c.data.episodes_per_task, 500);
    // Every listed key can be set to its own value.
    let base = Config::preset(Preset::Cpu);
    for key in base.keys() {
        let mut c = base.clone();
        c.set_value(&key, base.get(&key).unwrap()).unwrap();
        assert_eq!(c, base, "{key}");
    }
}

#[test]
fn unknown_key_is_named() {
    let err = set(&["env.gird=6"]).unwrap_err();
    assert!(matches!(&err, ConfigError::UnknownKey { key, .. } if key == "env.gird"));
    let msg = err.to_string();
    assert!(
        msg.contains("env.gird") && msg.contains("env.grid"),
        "{msg}"
    );
    let msg = set(&["meta.kl_wieght=0.1"]).unwrap_err().to_string();
    assert!(
        msg.contains("meta.kl_wieght") && msg.contains("meta.kl_weight"),
        "{msg}"
    );
    assert!(
        set(&["nosuch.key=1"])
            .unwrap_err()
            .to_string()
            .contains("nosuch.key")
    );
    assert!(
        set(&["env.grid.x=1"])
            .unwrap_err()
            .to_string()
            .contains("env.grid.x")
    );
}

#[test]
fn wrong_type_is_named() {
    let err = set(&["env.grid=seven"]).unwrap_err();
    assert!(
        matches!(&err, ConfigError::WrongType { key, .. } if key == "env.grid"),
        "{err}"
    );
    assert!(err.to_string().contains("integer"), "{err}");
    let err = set(&["env.grid=6.5"]).unwrap_err();
    assert!(err.to_string().contains("env.grid"), "{err}");
    let err = set(&["base.obs=pixels"]).unwrap_err();
    assert!(err.to_string().contains("base.obs"), "{err}");
    let err = set(&["env=3"]).unwrap_err();
    assert!(err.to_string().contains("section"), "{err}");
    assert!(matches!(
        set(&["env.grid"]).unwrap_err(),
        ConfigError::Syntax(_)
    ));
}

#[test]
fn out_of_range_values_are_named() {
    for (o, key) in [
        ("env.grid=1", "env.grid"),
        ("env.grid=-3", "env.grid"),
        ("env.walls=41", "env.walls"),
        ("data.epsilon=1.5", "data.epsilon"),
        ("data.episodes_per_task=0", "data.episodes_per_task"),
        ("env.max_steps=0", "env.max_steps"),
        ("meta.val_fraction=0", "meta.val_fraction"),
        ("meta.embedder_layers=0", "meta.embedder_layers"),
        ("meta.obs_weight=-1", "meta.obs_weight"),
        ("meta.obs_weight=0.5", "base.obs_weight"),
    ] {
        let err = set(&[o]).unwrap_err();
        assert!(err.to_string().contains(key), "{o}: {err}");
    }
}

#[test]
fn task_colours_beyond_the_grid_are_rejected() {
    let err = set(&["data.tasks=0-1-9"]).unwrap_err();
    let msg = err.to_string();
    assert!(
        msg.contains("data.tasks") && msg.contains("colour 9"),
        "{msg}"
    );
    // Fewer colours make the Table A1 tasks invalid.
    let err = set(&["env.colours=6"]).unwrap_err();
    assert!(err.to_string().contains("data.tasks"), "{err}");
}

#[test]
fn a_bidirectional_embedder_needs_an_even_embedding() {
    let err = set(&["meta.embedder=bidirectional", "meta.n_s=33"]).unwrap_err();
    assert!(err.to_string().contains("meta.n_s"), "{err}");
    let c = set(&["meta.embedder=bidirectional", "meta.embedder_layers=2"]).unwrap();
    assert_eq!(
        c.meta.embedder,
        tempo::stages::meta::Embedder::Bidirectional
    );
    assert!(set(&["meta.embedder=pooled"]).is_err());
}

#[test]
fn a_learning_rate_warm_up_must_end_before_the_last_step() {
    let err = set(&["base.steps=100", "base.lr_warmup=100"]).unwrap_err();
    assert!(
        err.to_string().contains("base.lr_warmup") && err.to_string().contains("100"),
        "{err}"
    );
    let c = set(&[
        "base.lr_warmup=99",
        "base.steps=100",
        "base.lr_decay=cosine",
    ])
    .unwrap();
    assert_eq!(c.base.lr_decay, tempo::train::LrDecay::Cosine);
    assert!(set(&["base.lr_decay=linear"]).is_err());
}

#[test]
fn every_key_has_a_doc_line_and_every_number_a_range() {
    let c = Config::preset(Preset::Paper);
    for key in c.keys() {
        let doc = Config::key_doc(&key).unwrap_or_else(|| panic!("{key} has no key entry"));
        assert!(!doc.doc_line().is_empty(), "{key} has no doc line");
        let numeric = matches!(
            c.get(&key).unwrap(),
            toml::Value::Integer(_) | toml::Value::Float(_)
        );
        assert_eq!(
            numeric,
            doc.range.is_some(),
            "{key}: a number needs a range"
        );
        let fits = matches!(
            (doc.range, c.get(&key).unwrap()),
            (
                Some(tempo::config::Range::Int { .. }),
                toml::Value::Integer(_)
            ) | (
                Some(tempo::config::Range::Float { .. }),
                toml::Value::Float(_)
            ) | (None, _)
        );
        assert!(fits, "{key}: its range does not fit its type");
    }
}

#[test]
fn non_finite_numbers_are_refused() {
    for o in [
        "base.weight_decay=nan",
        "base.grad_clip=inf",
        "meta.gumbel_temperature=inf",
        "meta.weight_decay=-inf",
        "base.init_scale=0",
    ] {
        let key = o.split('=').next().unwrap();
        let err = set(&[o]).unwrap_err().to_string();
        assert!(err.contains(key), "{o}: {err}");
    }
}

#[test]
fn a_stored_config_from_before_a_stage_existed_is_read_with_the_current_section() {
    let mut made = Config::preset(Preset::Ci);
    made.meta.kl_weight = 0.3;
    let mut table: toml::Table = toml::from_str(&made.to_toml()).unwrap();
    table.remove("rl").expect("an rl section");
    let old = toml::to_string(&table).unwrap();
    assert!(
        toml::from_str::<Config>(&old).is_err(),
        "a plain parse needs every section"
    );
    let mut current = Config::preset(Preset::Ci);
    current.rl.seed = 5;
    let read = Config::from_stored(&old, &current).unwrap();
    assert_eq!(read.meta, made.meta, "its own sections are kept");
    assert_eq!(
        read.rl, current.rl,
        "the missing one comes from the current configuration"
    );
}

/// Keys are read and set in place (a sweep of a million runs sets a few per run); that must mean
/// exactly what the TOML tree of the whole configuration says.
#[test]
fn leaf_keys_read_and_write_in_place_as_through_the_toml_tree() {
    for preset in [Preset::Paper, Preset::Cpu, Preset::Ci] {
        let config = Config::preset(preset);
        let tree = toml::Value::try_from(&config).unwrap();
        for (name, _) in Config::sections() {
            assert_eq!(config.get(name).unwrap(), tree[name], "{name}");
        }
        for key in config.keys() {
            let (section, leaf) = key.split_once('.').unwrap();
            let value = config.get(&key).unwrap();
            assert_eq!(value, tree[section][leaf], "{key}");
            let mut again = config.clone();
            again.set_value(&key, value.clone()).unwrap();
            assert_eq!(
                again, config,
                "setting {key} to its own value changes nothing"
            );
        }
    }
    let mut c = Config::preset(Preset::Ci);
    c.set_value("meta.kl_weight", toml::Value::Integer(2))
        .unwrap();
    assert_eq!(c.meta.kl_weight, 2.0, "an integer stands for a number");
    let e = c
        .set_value("meta.kl_weight", toml::Value::String("x".into()))
        .unwrap_err();
    assert!(matches!(e, ConfigError::WrongType { .. }), "{e}");
    let e = c
        .set_value("meta.base", toml::Value::String("thawed".into()))
        .unwrap_err();
    assert_eq!(e.key(), Some("meta.base"), "{e}");
    let e = c
        .set_value("meta.no_such_key", toml::Value::Integer(1))
        .unwrap_err();
    assert!(matches!(e, ConfigError::UnknownKey { .. }), "{e}");
}

/// A key added to a section that stores already hold (`#[since = …]`) must not orphan their
/// jobs: a stored section without it reads as its value before it existed, and a job hashes the
/// same with the key at that value as without it. Any other key is still required.
#[test]
fn a_key_added_later_reads_and_hashes_as_before_it_existed() {
    use std::collections::BTreeMap;
    use tempo::stages::base::BaseConfig;
    use tempo::sweep::plan::job_hash;

    // The paper's schedule is constant: lr_warmup and lr_decay at the values they had before
    // they existed.
    let base = Config::preset(Preset::Paper).base;
    let mut stored: toml::Table = toml::from_str(&toml::to_string(&base).unwrap()).unwrap();
    for key in ["lr_warmup", "lr_decay"] {
        stored.remove(key).expect("the key is in today's section");
    }
    let read: BaseConfig = toml::from_str(&toml::to_string(&stored).unwrap()).unwrap();
    assert_eq!(
        read, base,
        "the missing keys take their values from before they existed"
    );
    let mut incomplete = stored.clone();
    incomplete.remove("steps");
    let err = toml::from_str::<BaseConfig>(&toml::to_string(&incomplete).unwrap()).unwrap_err();
    assert!(err.to_string().contains("steps"), "{err}");

    let hash = |section: toml::Table| {
        let mut t = toml::Table::new();
        t.insert("base".into(), toml::Value::Table(section));
        job_hash("base", 1, &toml::Value::Table(t), &BTreeMap::new())
    };
    let today: toml::Table = toml::from_str(&toml::to_string(&base).unwrap()).unwrap();
    assert_eq!(
        hash(today.clone()),
        hash(stored),
        "the same job as before the keys existed"
    );
    let mut warmed = today;
    warmed.insert("lr_warmup".into(), toml::Value::Integer(100));
    assert_ne!(
        hash(warmed),
        hash(toml::from_str(&toml::to_string(&base).unwrap()).unwrap()),
        "a value other than the old behaviour is a different job"
    );
    // Every `since` value is one the key accepts (it is what older stores run with).
    for (name, keys) in Config::sections() {
        for key in keys.iter().filter(|k| k.since.is_some()) {
            let v = (key.since.unwrap())();
            let text = format!("{name}.{}={}", key.name, v);
            assert!(set(&[&text]).is_ok(), "{text}");
        }
    }
}
