//! The Dockerfile as Docker reads it: logical lines, stages, and the words
//! of the instructions the tests look at.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::OnceLock;

use crate::read;

#[derive(Debug)]
pub(crate) struct Instruction {
    pub(crate) keyword: String,
    pub(crate) args: String,
}

#[derive(Debug)]
pub(crate) struct Stage {
    pub(crate) base: String,
    pub(crate) name: Option<String>,
    pub(crate) instructions: Vec<Instruction>,
}

impl Stage {
    pub(crate) fn label(&self) -> &str {
        self.name.as_deref().unwrap_or(&self.base)
    }

    pub(crate) fn all(&self, keyword: &'static str) -> impl Iterator<Item = &Instruction> {
        self.instructions
            .iter()
            .filter(move |i| i.keyword == keyword)
    }

    /// The one that takes effect: Docker keeps the last.
    pub(crate) fn last(&self, keyword: &'static str) -> Option<&Instruction> {
        self.all(keyword).last()
    }

    pub(crate) fn env(&self) -> BTreeMap<String, String> {
        let mut env = BTreeMap::new();
        for instruction in self.all("ENV") {
            let words = shell_words(&instruction.args);
            if words.first().is_some_and(|w| w.contains('=')) {
                for word in words {
                    let (k, v) = word
                        .split_once('=')
                        .unwrap_or_else(|| panic!("ENV {}: {word} is not K=V", instruction.args));
                    env.insert(k.to_string(), v.to_string());
                }
            } else if let Some((k, v)) = instruction.args.trim().split_once(char::is_whitespace) {
                env.insert(k.to_string(), v.trim().to_string());
            }
        }
        env
    }

    /// The commands of its RUN instructions, split at `&&` and `;`.
    pub(crate) fn commands(&self) -> Vec<Vec<String>> {
        self.all("RUN")
            .flat_map(|i| {
                i.args
                    .split("&&")
                    .flat_map(|part| part.split(';'))
                    .map(shell_words)
                    .collect::<Vec<_>>()
            })
            .collect()
    }
}

pub(crate) struct Dockerfile {
    pub(crate) stages: Vec<Stage>,
}

impl Dockerfile {
    pub(crate) fn parse(text: &str) -> Dockerfile {
        let mut logical = Vec::new();
        let mut pending = String::new();
        for line in text.lines() {
            let trimmed = line.trim();
            // Docker drops comment lines even inside a continuation.
            if trimmed.starts_with('#') || (trimmed.is_empty() && pending.is_empty()) {
                continue;
            }
            match trimmed.strip_suffix('\\') {
                Some(part) => {
                    pending.push_str(part);
                    pending.push(' ');
                }
                None => {
                    pending.push_str(trimmed);
                    logical.push(std::mem::take(&mut pending));
                }
            }
        }
        let mut stages: Vec<Stage> = Vec::new();
        // ARGs before the first FROM, which FROM lines may use, with their defaults.
        let mut global_args: BTreeMap<String, String> = BTreeMap::new();
        for line in logical.iter().filter(|l| !l.trim().is_empty()) {
            let (keyword, args) = line.split_once(char::is_whitespace).unwrap_or((line, ""));
            let keyword = keyword.to_ascii_uppercase();
            if keyword == "FROM" {
                let words: Vec<&str> = args
                    .split_whitespace()
                    .filter(|w| !w.starts_with("--"))
                    .collect();
                let name = match words.as_slice() {
                    [_] => None,
                    [_, r#as, name] if r#as.eq_ignore_ascii_case("as") => Some(name.to_string()),
                    _ => panic!("Dockerfile: cannot read `FROM {args}`"),
                };
                stages.push(Stage {
                    base: expand(words[0], &global_args),
                    name,
                    instructions: Vec::new(),
                });
            } else if let Some(stage) = stages.last_mut() {
                stage.instructions.push(Instruction {
                    keyword,
                    args: args.trim().to_string(),
                });
            } else {
                assert_eq!(
                    keyword, "ARG",
                    "Dockerfile: {keyword} before the first FROM"
                );
                let (name, default) = args.trim().split_once('=').unwrap_or((args.trim(), ""));
                global_args.insert(name.to_string(), default.to_string());
            }
        }
        assert!(!stages.is_empty(), "the Dockerfile has no FROM");
        Dockerfile { stages }
    }

    pub(crate) fn stage(&self, name: &str) -> Option<&Stage> {
        self.stages.iter().find(|s| s.name.as_deref() == Some(name))
    }

    /// The last stage is the image `docker build` produces.
    pub(crate) fn runtime(&self) -> &Stage {
        self.stages.last().unwrap()
    }

    /// The stage that runs `cargo build`.
    pub(crate) fn builder(&self) -> &Stage {
        self.stages
            .iter()
            .find(|s| s.commands().iter().any(|c| c.starts_with(&cargo_build())))
            .expect("no Dockerfile stage runs `cargo build`")
    }

    /// The registry image a stage starts from, through `FROM <stage>`.
    pub(crate) fn external_base<'a>(&'a self, stage: &'a Stage) -> &'a str {
        match self.stage(&stage.base) {
            Some(parent) => self.external_base(parent),
            None => &stage.base,
        }
    }
}

/// `${NAME}` and `$NAME` replaced by the ARG's default, as a build without
/// `--build-arg` sees them.
fn expand(word: &str, args: &BTreeMap<String, String>) -> String {
    let mut out = word.to_string();
    for (name, default) in args {
        out = out
            .replace(&format!("${{{name}}}"), default)
            .replace(&format!("${name}"), default);
    }
    assert!(
        !out.contains('$'),
        "Dockerfile: FROM {word} names an ARG it does not declare"
    );
    out
}

pub(crate) fn dockerfile() -> &'static Dockerfile {
    static FILE: OnceLock<Dockerfile> = OnceLock::new();
    FILE.get_or_init(|| Dockerfile::parse(&read("Dockerfile")))
}

pub(crate) fn cargo_build() -> Vec<String> {
    vec!["cargo".into(), "build".into()]
}

/// Words as a POSIX shell splits them: quotes group, backslash escapes.
pub(crate) fn shell_words(text: &str) -> Vec<String> {
    let mut words = Vec::new();
    let mut word = String::new();
    let mut in_word = false;
    let mut quote = None;
    let mut chars = text.chars();
    while let Some(c) = chars.next() {
        match (quote, c) {
            (Some(q), c) if c == q => quote = None,
            (Some('"'), '\\') | (None, '\\') => word.extend(chars.next()),
            (Some(_), c) => word.push(c),
            (None, '"' | '\'') => {
                quote = Some(c);
                in_word = true;
            }
            (None, c) if c.is_whitespace() => {
                if in_word {
                    words.push(std::mem::take(&mut word));
                    in_word = false;
                }
            }
            (None, c) => {
                word.push(c);
                in_word = true;
            }
        }
    }
    if in_word {
        words.push(word);
    }
    words
}

/// An exec-form JSON array, or shell form split into words.
pub(crate) fn command_words(args: &str) -> Vec<String> {
    if args.trim_start().starts_with('[') {
        serde_json::from_str(args).unwrap_or_else(|e| panic!("not a JSON array: {args}: {e}"))
    } else {
        shell_words(args)
    }
}

/// The argv of the image's HEALTHCHECK, without its options and `CMD`.
pub(crate) fn image_healthcheck() -> Vec<String> {
    let runtime = dockerfile().runtime();
    let args = &runtime
        .last("HEALTHCHECK")
        .expect("the runtime stage has no HEALTHCHECK")
        .args;
    let mut rest = args.trim();
    while rest.starts_with("--") {
        rest = rest
            .split_once(char::is_whitespace)
            .map_or("", |(_, r)| r)
            .trim_start();
    }
    let command = rest
        .strip_prefix("CMD")
        .unwrap_or_else(|| panic!("HEALTHCHECK {args}: expected CMD"));
    command_words(command)
}

pub(crate) fn exposed_ports() -> BTreeSet<u16> {
    dockerfile()
        .runtime()
        .all("EXPOSE")
        .flat_map(|i| shell_words(&i.args))
        .map(|p| {
            let number = p.strip_suffix("/tcp").unwrap_or(&p);
            number
                .parse()
                .unwrap_or_else(|_| panic!("EXPOSE {p}: not a TCP port"))
        })
        .collect()
}

/// The Debian release an image is built on, from its tag.
pub(crate) fn debian_release(image: &str) -> &'static str {
    const RELEASES: [&str; 6] = ["buster", "bullseye", "bookworm", "trixie", "forky", "duke"];
    let tag = image.rsplit_once(':').map_or("", |(_, tag)| tag);
    RELEASES
        .into_iter()
        .find(|r| tag.contains(r))
        .unwrap_or_else(|| {
            panic!("cannot tell the Debian release of {image}; use a tag that names it")
        })
}
