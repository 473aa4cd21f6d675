//! A benchmark binary's `--name value` flags, checked against its usage line: a typo must
//! stop the run, not time the defaults and report them as what was asked for.

use std::str::FromStr;

pub struct Flags {
    args: Vec<String>,
}

impl Flags {
    /// The process's arguments. `--help` prints `usage` and exits; a flag `usage` does not
    /// name as `[--flag …]`, or one without its value, is an error.
    pub fn parse(usage: &str) -> anyhow::Result<Self> {
        let args: Vec<String> = std::env::args().skip(1).collect();
        if args.iter().any(|a| a == "--help" || a == "-h") {
            println!("{usage}");
            std::process::exit(0);
        }
        let program = usage.split_whitespace().next().unwrap_or_default();
        for pair in args.chunks(2) {
            let known = usage.contains(&format!("[{} ", pair[0]));
            anyhow::ensure!(known && pair.len() == 2, "{program}: {:?} is not one of its flags followed by a value; usage: {usage}", pair[0]);
        }
        Ok(Self { args })
    }

    /// The value given for `name`, if it was given.
    pub fn optional(&self, name: &str) -> Option<&str> {
        self.args.chunks(2).find(|pair| pair[0] == name).map(|pair| pair[1].as_str())
    }

    /// The value given for `name`, else `default`, parsed.
    pub fn value<T: FromStr>(&self, name: &str, default: &str) -> anyhow::Result<T>
    where
        T::Err: std::fmt::Display,
    {
        let text = self.optional(name).unwrap_or(default);
        text.parse().map_err(|e| anyhow::anyhow!("{name} {text:?}: {e}"))
    }
}
