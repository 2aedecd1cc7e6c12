//! The report's prose as Markdown templates (`templates/*.md`) with named
//! placeholders, `{{name}}`, that [`fill`] replaces by their values.
//!
//! A template is the exact text it adds to the report: it ends with its
//! last line's newline and no blank line (the report adds the blank line
//! after a paragraph). A value goes in as it is; one that holds lines (a
//! table's rows, a list) holds them whole, newlines included, so such a
//! placeholder on a template's last line leaves a blank line after them.

use std::fmt::{Display, Write as _};

/// A template and the file it came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Template {
    /// Its file name under `templates/`.
    pub name: &'static str,
    pub text: &'static str,
}

/// The template `templates/<file>`, read in at compile time.
macro_rules! template {
    ($file:literal) => {
        $crate::template::Template {
            name: $file,
            text: include_str!(concat!(env!("CARGO_MANIFEST_DIR"), "/templates/", $file)),
        }
    };
}
pub(crate) use template;

/// A template that [`fill`] cannot fill as asked: the code and the
/// template disagree on its placeholders.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TemplateError {
    #[error("template {template}: no value for its placeholder {{{{{placeholder}}}}}")]
    Unfilled {
        template: &'static str,
        placeholder: String,
    },
    #[error("template {template}: a value for {{{{{placeholder}}}}}, which it does not have")]
    Unknown {
        template: &'static str,
        placeholder: String,
    },
    #[error("template {template}: two values for {{{{{placeholder}}}}}")]
    Twice {
        template: &'static str,
        placeholder: String,
    },
    #[error(
        "template {template}: '{{{{' at byte {at} opens no placeholder (a name of a-z, 0-9, _ and -, then '}}}}')"
    )]
    Malformed { template: &'static str, at: usize },
}

/// `template` with each `{{name}}` replaced by the value of `name` in
/// `values`. Every placeholder needs a value and every value a
/// placeholder; one may stand in the template more than once.
pub fn fill(template: Template, values: &[(&str, &dyn Display)]) -> Result<String, TemplateError> {
    for (i, (name, _)) in values.iter().enumerate() {
        if values[..i].iter().any(|(other, _)| other == name) {
            return Err(TemplateError::Twice {
                template: template.name,
                placeholder: name.to_string(),
            });
        }
    }
    let mut used = vec![false; values.len()];
    let mut out = String::with_capacity(template.text.len());
    let mut rest = template.text;
    while let Some(open) = rest.find("{{") {
        let at = template.text.len() - rest.len() + open;
        out.push_str(&rest[..open]);
        let after = &rest[open + 2..];
        let name = after
            .find("}}")
            .map(|close| &after[..close])
            .filter(|name| {
                !name.is_empty()
                    && name.chars().all(|c| {
                        c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '-'
                    })
            })
            .ok_or(TemplateError::Malformed {
                template: template.name,
                at,
            })?;
        let i = values
            .iter()
            .position(|(known, _)| *known == name)
            .ok_or_else(|| TemplateError::Unfilled {
                template: template.name,
                placeholder: name.to_string(),
            })?;
        used[i] = true;
        let _ = write!(out, "{}", values[i].1);
        rest = &after[name.len() + 2..];
    }
    out.push_str(rest);
    match used.iter().position(|&u| !u) {
        Some(i) => Err(TemplateError::Unknown {
            template: template.name,
            placeholder: values[i].0.to_string(),
        }),
        None => Ok(out),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GREETING: Template = Template {
        name: "greeting.md",
        text: "Hello {{who}}, {{n}} times: {{who}}!\n",
    };

    #[test]
    fn fills_every_placeholder_with_its_value() {
        assert_eq!(
            fill(GREETING, &[("who", &"world"), ("n", &3)]),
            Ok("Hello world, 3 times: world!\n".to_string())
        );
        // A value is not read for placeholders of its own.
        assert_eq!(
            fill(GREETING, &[("n", &"{{n}}"), ("who", &"{{who}}")]),
            Ok("Hello {{who}}, {{n}} times: {{who}}!\n".to_string())
        );
        let plain = Template {
            name: "plain.md",
            text: "no placeholder { here }\n",
        };
        assert_eq!(fill(plain, &[]), Ok(plain.text.to_string()));
    }

    #[test]
    fn a_placeholder_left_unfilled_is_an_error() {
        assert_eq!(
            fill(GREETING, &[("who", &"world")]),
            Err(TemplateError::Unfilled {
                template: "greeting.md",
                placeholder: "n".into()
            })
        );
    }

    #[test]
    fn a_value_without_a_placeholder_is_an_error() {
        let error = fill(GREETING, &[("who", &"world"), ("n", &3), ("whom", &"x")]).unwrap_err();
        assert_eq!(
            error,
            TemplateError::Unknown {
                template: "greeting.md",
                placeholder: "whom".into()
            }
        );
        assert_eq!(
            error.to_string(),
            "template greeting.md: a value for {{whom}}, which it does not have"
        );
        assert_eq!(
            fill(GREETING, &[("who", &"a"), ("n", &1), ("who", &"b")]),
            Err(TemplateError::Twice {
                template: "greeting.md",
                placeholder: "who".into()
            })
        );
    }

    #[test]
    fn a_brace_pair_that_opens_no_placeholder_is_an_error() {
        for text in [
            "open {{who\n",
            "empty {{}}\n",
            "spaced {{ who }}\n",
            "upper {{Who}}\n",
        ] {
            let template = Template {
                name: "bad.md",
                text,
            };
            assert!(
                matches!(
                    fill(template, &[("who", &"x")]),
                    Err(TemplateError::Malformed { at, .. }) if text[at..].starts_with("{{")
                ),
                "{text:?}"
            );
        }
    }
}
