//! The command-line reference, generated from clap's own metadata (the same text as
//! `lmoe <command> --help`), and shell completions: `lmoe completions SHELL` and
//! `lmoe completions markdown`, which writes `docs/cli.md`. A test fails when the committed
//! page differs from what the code generates, so the docs cannot drift from the flags.

use std::fmt::Write;

use clap::{Arg, ArgAction, Command};

/// What `lmoe completions` writes.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Output {
    Bash,
    Zsh,
    Fish,
    Elvish,
    Powershell,
    /// The Markdown reference of every command and flag (`docs/cli.md`).
    Markdown,
}

#[derive(clap::Args, Debug, Clone)]
pub struct Completions {
    /// A shell's completion script, or `markdown` for the reference page.
    #[arg(value_enum)]
    pub output: Output,
}

/// Print the completion script or the reference for `cmd` on stdout.
pub fn run(a: Completions, mut cmd: Command) {
    use clap_complete::Shell;
    let shell = match a.output {
        Output::Markdown => {
            print!("{}", markdown(&cmd));
            return;
        }
        Output::Bash => Shell::Bash,
        Output::Zsh => Shell::Zsh,
        Output::Fish => Shell::Fish,
        Output::Elvish => Shell::Elvish,
        Output::Powershell => Shell::PowerShell,
    };
    clap_complete::generate(shell, &mut cmd, "lmoe", &mut std::io::stdout());
}

/// The reference page: a contents list, then each command (subcommands nested) with its
/// description, usage and every argument with its value, default, choices and help.
pub fn markdown(cmd: &Command) -> String {
    let mut cmd = cmd.clone();
    cmd.build();
    let mut s = String::new();
    let _ = writeln!(s, "# `lmoe` command-line reference\n");
    let _ = writeln!(
        s,
        "Generated from the code by `lmoe completions markdown` (a test checks that this page is current); \
         `lmoe COMMAND --help` prints the same text. Shell completions: `lmoe completions bash|zsh|fish|elvish|powershell`.\n"
    );
    let mut toc = String::new();
    let mut body = String::new();
    for sub in visible(&cmd) {
        command(&mut toc, &mut body, sub, "lmoe", 0);
    }
    s.push_str(&toc);
    s.push('\n');
    s.push_str(&body);
    s
}

fn visible(cmd: &Command) -> impl Iterator<Item = &Command> {
    cmd.get_subcommands().filter(|c| !c.is_hide_set() && c.get_name() != "help")
}

fn command(toc: &mut String, body: &mut String, cmd: &Command, parent: &str, depth: usize) {
    let path = format!("{parent} {}", cmd.get_name());
    let anchor = path.replace(' ', "-");
    let about = cmd.get_about().map(|a| a.to_string()).unwrap_or_default();
    let _ = writeln!(toc, "{}- [`{path}`](#{anchor}): {}", "  ".repeat(depth), first_line(&about));
    let _ = writeln!(body, "<a id=\"{anchor}\"></a>\n\n## `{path}`\n");
    let long = cmd.get_long_about().map(|a| a.to_string()).unwrap_or(about);
    if !long.is_empty() {
        let _ = writeln!(body, "{}\n", long.trim());
    }
    let mut c = cmd.clone().bin_name(&path);
    let usage = c.render_usage().to_string();
    let usage = usage.trim_start_matches("Usage:").trim();
    let _ = writeln!(body, "```text\n{usage}\n```\n");
    let args: Vec<&Arg> = cmd
        .get_arguments()
        .filter(|a| !a.is_hide_set() && !matches!(a.get_id().as_str(), "help" | "version"))
        .collect();
    for a in &args {
        let _ = writeln!(body, "- {}", argument(a));
    }
    if !args.is_empty() {
        body.push('\n');
    }
    for sub in visible(cmd) {
        command(toc, body, sub, &path, depth + 1);
    }
}

fn first_line(s: &str) -> String {
    s.lines().next().unwrap_or("").trim().to_string()
}

/// One argument as a list item: its spelling, value, default, choices and help on one line.
fn argument(a: &Arg) -> String {
    let takes_value = matches!(a.get_action(), ArgAction::Set | ArgAction::Append);
    let value = a.get_value_names().map(|v| v.iter().map(|n| format!("<{n}>")).collect::<Vec<_>>().join(" "));
    let value = value.unwrap_or_else(|| format!("<{}>", a.get_id().as_str().to_uppercase()));
    let v = match takes_value {
        true => format!(" {value}"),
        false => String::new(),
    };
    let spelling = match (a.get_long(), a.get_short()) {
        (Some(l), Some(c)) => format!("`-{c}`, `--{l}{v}`"),
        (Some(l), None) => format!("`--{l}{v}`"),
        (None, Some(c)) => format!("`-{c}{v}`"),
        (None, None) => format!("`{value}`"),
    };
    let mut extra = Vec::new();
    if a.is_required_set() {
        extra.push("required".to_string());
    }
    if matches!(a.get_action(), ArgAction::Append) {
        extra.push("repeatable".to_string());
    }
    let defaults: Vec<String> = a.get_default_values().iter().map(|v| v.to_string_lossy().into_owned()).collect();
    if takes_value && !defaults.is_empty() {
        extra.push(format!("default `{}`", defaults.join(",")));
    }
    let choices: Vec<String> =
        a.get_possible_values().iter().filter(|p| !p.is_hide_set()).map(|p| format!("`{}`", p.get_name())).collect();
    if takes_value && !choices.is_empty() {
        extra.push(format!("one of {}", choices.join(", ")));
    }
    let help = a.get_long_help().or(a.get_help()).map(|h| h.to_string()).unwrap_or_default();
    let help = help.split_whitespace().collect::<Vec<_>>().join(" ");
    let extra = if extra.is_empty() { String::new() } else { format!(" ({})", extra.join("; ")) };
    let sep = if help.is_empty() { "" } else { ": " };
    format!("{spelling}{extra}{sep}{help}")
}
