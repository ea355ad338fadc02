//! TOML files that start from a named preset: `preset = "..."` at the top level picks the base,
//! then every key of the file overrides it, tables merged key by key at any depth. The model
//! config (`salt::SaltConfig`) and the environment config (`salt_sim::EnvConfig`) are read this
//! way; `overlay_defaults` serves sections whose base is a type's `Default`.

use anyhow::{bail, Context, Result};
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::path::Path;

/// A config with named presets, read from a preset name or a TOML file.
pub trait PresetConfig: Serialize + DeserializeOwned {
    /// What such a file holds, for error messages ("SALT config", "environment config").
    const WHAT: &'static str;
    fn preset(name: &str) -> Result<Self>;
    /// Ranges and relations of the values; a file that fails it is refused, naming the file.
    fn validate(&self) -> Result<()>;
}

/// A TOML file: its `preset`, if any, with the file's keys on top. Unknown keys, missing keys
/// (without a preset) and values out of range are errors naming the file.
pub fn from_toml_file<T: PresetConfig>(path: &Path) -> Result<T> {
    let text = std::fs::read_to_string(path).with_context(|| format!("cannot read {} {}", T::WHAT, path.display()))?;
    let mut table: toml::Table = text.parse().with_context(|| format!("{}: not valid TOML", path.display()))?;
    let mut merged = match table.remove("preset") {
        Some(toml::Value::String(p)) => toml::Table::try_from(T::preset(&p).with_context(|| path.display().to_string())?)?,
        Some(_) => bail!("{}: 'preset' must be a string", path.display()),
        None => toml::Table::new(),
    };
    merge(&mut merged, table);
    let cfg: T = merged.try_into().with_context(|| format!("{}: invalid {}", path.display(), T::WHAT))?;
    cfg.validate().with_context(|| path.display().to_string())?;
    Ok(cfg)
}

/// A preset name, or a path ending in `.toml`.
pub fn resolve<T: PresetConfig>(name_or_path: &str) -> Result<T> {
    if name_or_path.ends_with(".toml") {
        from_toml_file(Path::new(name_or_path))
    } else {
        T::preset(name_or_path)
    }
}

/// `over`'s keys written into `base`; where both hold a table, merged key by key.
pub fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// `T::default()` with the given keys on top: keys `T` does not know are its own errors (with
/// `deny_unknown_fields`), and keys left out keep their defaults.
pub fn overlay_defaults<T: Default + Serialize + DeserializeOwned>(over: toml::Table) -> Result<T, toml::de::Error> {
    let mut base = toml::Table::try_from(T::default()).expect("a config's defaults serialise to TOML");
    merge(&mut base, over);
    base.try_into()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Default, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        a: u32,
        b: u32,
    }

    #[derive(Debug, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Demo {
        name: String,
        inner: Inner,
    }

    impl PresetConfig for Demo {
        const WHAT: &'static str = "demo config";
        fn preset(name: &str) -> Result<Self> {
            match name {
                "base" => Ok(Demo { name: "base".into(), inner: Inner { a: 1, b: 2 } }),
                _ => bail!("unknown preset '{name}'"),
            }
        }
        fn validate(&self) -> Result<()> {
            if self.inner.a > 100 {
                bail!("inner.a must be at most 100");
            }
            Ok(())
        }
    }

    fn file(text: &str) -> (tempfile::TempDir, std::path::PathBuf) {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("c.toml");
        std::fs::write(&path, text).unwrap();
        (dir, path)
    }

    #[test]
    fn a_file_overrides_its_preset_key_by_key_in_nested_tables() {
        let (_d, p) = file("preset = \"base\"\n[inner]\nb = 7\n");
        assert_eq!(from_toml_file::<Demo>(&p).unwrap(), Demo { name: "base".into(), inner: Inner { a: 1, b: 7 } });
        assert_eq!(resolve::<Demo>("base").unwrap().inner.b, 2);
    }

    #[test]
    fn bad_files_are_errors_naming_the_file_and_the_problem() {
        for (text, want) in [
            ("preset = \"nope\"\n", "unknown preset 'nope'"),
            ("preset = 3\n", "'preset' must be a string"),
            ("preset = \"base\"\n[inner]\nc = 1\n", "unknown field `c`"),
            ("name = \"x\"\n", "missing field `inner`"),
            ("preset = \"base\"\n[inner]\na = 1000\n", "at most 100"),
            ("preset = = 1", "not valid TOML"),
        ] {
            let (_d, p) = file(text);
            let e = format!("{:#}", from_toml_file::<Demo>(&p).unwrap_err());
            assert!(e.contains(&p.display().to_string()) && e.contains(want), "{text:?}: {e}");
        }
        let e = format!("{:#}", from_toml_file::<Demo>(Path::new("/nonexistent/c.toml")).unwrap_err());
        assert!(e.contains("cannot read demo config /nonexistent/c.toml"), "{e}");
    }

    #[test]
    fn defaults_are_overlaid_and_unknown_keys_refused() {
        let over: toml::Table = "b = 5".parse().unwrap();
        assert_eq!(overlay_defaults::<Inner>(over).unwrap(), Inner { a: 0, b: 5 });
        let over: toml::Table = "z = 5".parse().unwrap();
        assert!(overlay_defaults::<Inner>(over).unwrap_err().to_string().contains("unknown field `z`"));
    }
}
