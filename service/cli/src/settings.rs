//! `--config FILE` for `serve`, `camera` and `robot`: a TOML table of the command's own flags
//! (`namespace = "lab"`, `fps = 30`, `max-age = "200ms"`), read before the command line so
//! that a flag given there wins. The file's keys are the flags' long names (`max-age` or
//! `max_age`); a key the command does not have, or a value of the wrong kind, is refused by
//! name before anything starts.

use std::ffi::OsString;
use std::path::Path;

use anyhow::{bail, Context, Result};
use clap::{Args, Command};

/// The subcommands that take `--config`.
pub const CONFIGURABLE: [&str; 3] = ["serve", "camera", "robot"];

/// `--config`, flattened into each configurable subcommand (its help says what it does; the
/// file itself is expanded by [`expand`] before clap parses the line).
#[derive(Args, Debug, Clone)]
pub struct ConfigFile {
    /// A TOML file of this command's flags (`namespace = "lab"`, `fps = 30`), read before the
    /// command line: a flag given there wins. Unknown keys are refused by name.
    #[arg(long, value_name = "FILE")]
    pub config: Option<std::path::PathBuf>,
}

impl ConfigFile {
    /// Say where the settings came from (the log line a service manager keeps).
    pub fn log(&self) {
        if let Some(p) = &self.config {
            tracing::info!(file = %p.display(), "settings from the config file, then the command line");
        }
    }
}

/// The command line with the config file's flags put in front of the user's (after the
/// subcommand), and that subcommand, whose flags may now repeat; the line unchanged and
/// `None` when the subcommand is not configurable or has no `--config`.
pub fn expand(cmd: &Command, args: Vec<OsString>) -> Result<(Vec<OsString>, Option<String>)> {
    let Some((sub, path)) = configured(&args) else { return Ok((args, None)) };
    let sub_cmd = cmd.find_subcommand(sub).with_context(|| format!("no subcommand {sub}"))?;
    let text = std::fs::read_to_string(&path).with_context(|| format!("--config {}", path.display()))?;
    let from_file = flags(sub_cmd, sub, &path, &text, &args[2..])?;
    let sub = sub.to_string();
    let mut out = args[..2].to_vec();
    out.extend(from_file);
    out.extend_from_slice(&args[2..]);
    Ok((out, Some(sub)))
}

/// The configurable subcommand of a command line and its `--config` file, if both.
fn configured(args: &[OsString]) -> Option<(&str, std::path::PathBuf)> {
    let sub = args.get(1).and_then(|s| s.to_str()).filter(|s| CONFIGURABLE.contains(s))?;
    Some((sub, config_path(args.get(2..)?)?))
}

/// The value of `--config FILE` or `--config=FILE` among a subcommand's arguments.
fn config_path(args: &[OsString]) -> Option<std::path::PathBuf> {
    let mut it = args.iter();
    while let Some(a) = it.next() {
        let s = a.to_str()?;
        if s == "--" {
            return None;
        }
        if s == "--config" {
            return it.next().map(Into::into);
        }
        if let Some(v) = s.strip_prefix("--config=") {
            return Some(v.into());
        }
    }
    None
}

/// The flags a TOML text sets for `sub` (`--key value`, a switch as `--key` when true), less
/// those the command line `given` sets itself: it wins whole, so a repeatable flag there (say
/// `serve --checkpoint`) replaces the file's values rather than adding to them.
fn flags(cmd: &Command, sub: &str, path: &Path, text: &str, given: &[OsString]) -> Result<Vec<OsString>> {
    let file = path.display();
    let table: toml::Table = text.parse().map_err(|e: toml::de::Error| {
        anyhow::anyhow!("{file}: not TOML: {}", e.message().lines().next().unwrap_or("").trim())
    })?;
    let mut out = Vec::new();
    for (key, value) in &table {
        let long = key.replace('_', "-");
        let arg = cmd
            .get_arguments()
            .find(|a| a.get_long() == Some(long.as_str()) && !a.is_hide_set() && long != "config")
            .ok_or_else(|| {
                let known: Vec<&str> = cmd
                    .get_arguments()
                    .filter(|a| !a.is_hide_set())
                    .filter_map(|a| a.get_long())
                    .filter(|l| !matches!(*l, "config" | "help" | "version"))
                    .collect();
                anyhow::anyhow!("{file}: unknown key '{key}' for `lmoe {sub}` (its keys: {})", known.join(", "))
            })?;
        let flag = OsString::from(format!("--{long}"));
        let on_the_line = given
            .iter()
            .filter_map(|g| g.to_str())
            .take_while(|g| *g != "--")
            .any(|g| g == format!("--{long}") || g.starts_with(&format!("--{long}=")));
        if on_the_line {
            continue;
        }
        if !arg.get_action().takes_values() {
            match value {
                toml::Value::Boolean(true) => out.push(flag),
                toml::Value::Boolean(false) => {}
                other => bail!("{file}: '{key}' is a switch: true or false, not {}", other.type_str()),
            }
            continue;
        }
        let items: Vec<&toml::Value> = match value {
            toml::Value::Array(v) => v.iter().collect(),
            v => vec![v],
        };
        for v in items {
            let text = match v {
                toml::Value::String(s) => s.clone(),
                toml::Value::Integer(i) => i.to_string(),
                toml::Value::Float(f) => f.to_string(),
                toml::Value::Boolean(b) => b.to_string(),
                other => bail!("{file}: '{key}': expected a string, number or boolean, not {}", other.type_str()),
            };
            out.push(flag.clone());
            out.push(text.into());
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cmd() -> Command {
        Command::new("lmoe").subcommand(
            Command::new("robot")
                .arg(clap::Arg::new("namespace").long("namespace"))
                .arg(clap::Arg::new("max-age").long("max-age"))
                .arg(clap::Arg::new("json").long("json").action(clap::ArgAction::SetTrue))
                .arg(clap::Arg::new("checkpoint").long("checkpoint").action(clap::ArgAction::Append))
                .arg(clap::Arg::new("config").long("config")),
        )
    }

    fn expanded(toml: &str, line: &[&str]) -> Result<Vec<String>> {
        let dir = std::env::temp_dir().join(format!("lmoe-settings-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join(format!("{:x}.toml", xxhash_rust::xxh3::xxh3_64(toml.as_bytes())));
        std::fs::write(&path, toml).unwrap();
        let mut args: Vec<OsString> = vec!["lmoe".into(), "robot".into(), "--config".into(), path.clone().into()];
        args.extend(line.iter().map(OsString::from));
        let out = expand(&cmd(), args);
        std::fs::remove_file(&path).ok();
        let (out, sub) = out?;
        assert_eq!(sub.as_deref(), Some("robot"));
        Ok(out.into_iter().map(|s| s.into_string().unwrap()).skip(2).collect())
    }

    #[test]
    fn the_files_flags_come_first_and_the_command_line_wins() {
        let got = expanded("namespace = \"lab\"\nmax_age = \"200ms\"\njson = true\n", &["--namespace", "b"]).unwrap();
        let (file, line) = got.split_at(3);
        let mut pairs: Vec<&str> = file.iter().map(String::as_str).collect();
        pairs.sort();
        assert_eq!(pairs, ["--json", "--max-age", "200ms"], "the file's namespace gives way to the line's");
        assert_eq!(&line[line.len() - 2..], ["--namespace", "b"]);
        assert_eq!(
            expanded("json = false\n", &[]).unwrap().len(),
            2,
            "only --config FILE: a false switch adds nothing"
        );
    }

    #[test]
    fn a_repeatable_flag_on_the_command_line_replaces_the_files_values() {
        let got = expanded("checkpoint = [\"a=x\", \"b=y\"]\n", &[]).unwrap();
        assert_eq!(&got[..4], ["--checkpoint", "a=x", "--checkpoint", "b=y"]);
        let got = expanded("checkpoint = [\"a=x\", \"b=y\"]\nnamespace = \"lab\"\n", &["--checkpoint=c=z"]).unwrap();
        assert!(!got.iter().any(|g| g == "a=x" || g == "b=y"), "{got:?}");
        assert!(
            got.iter().any(|g| g == "lab") && got.last().map(String::as_str) == Some("--checkpoint=c=z"),
            "{got:?}"
        );
    }

    #[test]
    fn unknown_keys_and_wrong_kinds_are_refused_by_name() {
        let e = expanded("nmespace = \"lab\"\n", &[]).unwrap_err().to_string();
        assert!(e.contains("unknown key 'nmespace' for `lmoe robot`") && e.contains("namespace, max-age, json"), "{e}");
        let e = expanded("json = \"yes\"\n", &[]).unwrap_err().to_string();
        assert!(e.contains("'json' is a switch: true or false, not string"), "{e}");
        let e = expanded("[namespace]\nx = 1\n", &[]).unwrap_err().to_string();
        assert!(e.contains("'namespace': expected a string, number or boolean, not table"), "{e}");
        let e = expanded("namespace = \n", &[]).unwrap_err().to_string();
        assert!(e.contains("not TOML"), "{e}");
        let e = expanded("config = \"other.toml\"\n", &[]).unwrap_err().to_string();
        assert!(e.contains("unknown key 'config'"), "a config file does not name another: {e}");
    }
}
