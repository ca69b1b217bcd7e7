//! Where one request document ends, found in O(new bytes): requests are framed by the JSON value
//! itself, as Optimization Engine's server reads one document, so a document may span lines, and
//! consecutive documents on a connection (separated by whitespace or newlines) are answered in order.
//!
//! The framer only follows strings and bracket depth; the complete document is then parsed (and
//! its faults named) by serde_json. A document that does not start with `{` or `[` ends at the end of
//! its line (it is an error anyway). Whitespace between documents is dropped at once, never buffered.

/// What one byte did.
#[derive(Debug, PartialEq, Eq)]
pub(crate) enum Step {
    /// Whitespace between documents, the rest of the line after a document, or a skipped byte.
    Dropped,
    /// Whitespace between documents beyond the line a document ended on: the client is starting
    /// something, so the request timeout runs from here.
    Waiting,
    /// A byte of the current document (appended by the caller).
    Inside,
    /// A newline inside an unfinished container document (the caller may check it early).
    InsideNewline,
    /// The last byte of the current document (appended by the caller): answer it.
    Complete,
}

#[derive(Default)]
pub(crate) struct Framer {
    in_document: bool,
    container: bool,
    depth: usize,
    in_string: bool,
    escaped: bool,
    /// Just after a document: the rest of its line (spaces, `\r`, the `\n`) belongs to it.
    after_document: bool,
    /// After an error: drop everything up to the next newline, then start afresh.
    skipping: bool,
}

impl Framer {
    /// True while a document has started and not ended.
    pub(crate) fn in_document(&self) -> bool {
        self.in_document
    }

    /// Drop the rest of the current line: after an error, resynchronise at the next newline.
    pub(crate) fn skip_line(&mut self) {
        *self = Framer {
            skipping: true,
            ..Framer::default()
        };
    }

    pub(crate) fn skipping(&self) -> bool {
        self.skipping
    }

    pub(crate) fn push(&mut self, b: u8) -> Step {
        if self.skipping {
            if b == b'\n' {
                self.skipping = false;
            }
            return Step::Dropped;
        }
        if !self.in_document {
            if b.is_ascii_whitespace() {
                if self.after_document {
                    if b == b'\n' {
                        self.after_document = false;
                    }
                    return Step::Dropped;
                }
                return Step::Waiting;
            }
            self.after_document = false;
            self.in_document = true;
            self.container = b == b'{' || b == b'[';
            self.depth = usize::from(self.container);
            self.in_string = false;
            self.escaped = false;
            return Step::Inside;
        }
        if !self.container {
            if b != b'\n' {
                return Step::Inside;
            }
            // The newline ends this document and its line at once.
            let step = self.end();
            self.after_document = false;
            return step;
        }
        if self.in_string {
            self.string_byte(b);
            return if b == b'\n' {
                Step::InsideNewline
            } else {
                Step::Inside
            };
        }
        match b {
            b'"' => self.in_string = true,
            b'{' | b'[' => self.depth += 1,
            b'}' | b']' => {
                self.depth = self.depth.saturating_sub(1);
                if self.depth == 0 {
                    return self.end();
                }
            }
            b'\n' => return Step::InsideNewline,
            _ => {}
        }
        Step::Inside
    }

    /// Takes the longest prefix of `bytes` whose every byte [`Framer::push`] would answer with
    /// [`Step::Inside`] (the bulk of a document: digits, commas, names), with the same effect on the
    /// state, and returns its length; the byte after it (a newline, the document's last byte, or a
    /// byte outside a document) is left for `push`. So the caller copies a document a run at a time.
    pub(crate) fn inside_run(&mut self, bytes: &[u8]) -> usize {
        if !self.in_document || self.skipping {
            return 0;
        }
        if !self.container {
            return bytes
                .iter()
                .position(|&b| b == b'\n')
                .unwrap_or(bytes.len());
        }
        for (taken, &b) in bytes.iter().enumerate() {
            if b == b'\n' {
                return taken;
            }
            if self.in_string {
                self.string_byte(b);
                continue;
            }
            match b {
                b'"' => self.in_string = true,
                b'{' | b'[' => self.depth += 1,
                // The bracket that ends the document is `push`'s.
                b'}' | b']' if self.depth <= 1 => return taken,
                b'}' | b']' => self.depth -= 1,
                _ => {}
            }
        }
        bytes.len()
    }

    /// One byte inside a JSON string: a backslash escapes the next byte, an unescaped quote ends it.
    fn string_byte(&mut self, b: u8) {
        if self.escaped {
            self.escaped = false;
        } else if b == b'\\' {
            self.escaped = true;
        } else if b == b'"' {
            self.in_string = false;
        }
    }

    fn end(&mut self) -> Step {
        self.in_document = false;
        self.after_document = true;
        Step::Complete
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The documents `text` is framed into (the complete ones), as strings.
    fn frames(text: &str) -> Vec<String> {
        let mut framer = Framer::default();
        let (mut out, mut current) = (Vec::new(), Vec::new());
        for &b in text.as_bytes() {
            match framer.push(b) {
                Step::Inside | Step::InsideNewline => current.push(b),
                Step::Complete => {
                    current.push(b);
                    out.push(String::from_utf8_lossy(&current).into_owned());
                    current.clear();
                }
                Step::Dropped | Step::Waiting => {}
            }
        }
        out
    }

    #[test]
    fn documents_end_with_their_value_not_their_line() {
        assert_eq!(frames("{\n  \"Ping\": 1\n}"), ["{\n  \"Ping\": 1\n}"]);
        assert_eq!(
            frames("{\"Ping\":1}\r\n{\"Ping\":1} {\"Kill\":1}\n"),
            ["{\"Ping\":1}", "{\"Ping\":1}", "{\"Kill\":1}"]
        );
        assert_eq!(
            frames(r#"{"a":"}{\"]","b":[[]]}[1]"#),
            [r#"{"a":"}{\"]","b":[[]]}"#, "[1]"]
        );
        assert_eq!(frames("42 x\n"), ["42 x\n"]);
        assert_eq!(
            frames("{\"Run\":{\"parameter\":[1,2\n"),
            Vec::<String>::new()
        );
    }

    #[test]
    fn a_run_of_inside_bytes_is_exactly_what_push_would_take_byte_by_byte() {
        let texts = [
            "{\"Run\":{\"parameter\":[1,2.5e-3,-0.25],\"initial_penalty\":1}}\n{\"Ping\":1}",
            "{\n  \"a\": \"}{\\\"]\\\\\",\n  \"b\": [[], {\"c\": [1]}]\n}[1] 42 x\n  \"s\"\n[",
            "[[[[\"\\\\\"]]]]]]} {}{}\r\n\n",
        ];
        for text in texts {
            let bytes = text.as_bytes();
            for start_run_at in 0..bytes.len() {
                // Byte by byte throughout, against: byte by byte up to `start_run_at`, then runs.
                let mut one = Framer::default();
                let expected: Vec<Step> = bytes.iter().map(|&b| one.push(b)).collect();
                let mut other = Framer::default();
                let mut steps = Vec::new();
                let mut i = 0;
                while i < bytes.len() {
                    if i >= start_run_at {
                        let run = other.inside_run(&bytes[i..]);
                        steps.extend((0..run).map(|_| Step::Inside));
                        i += run;
                        if i == bytes.len() {
                            break;
                        }
                    }
                    steps.push(other.push(bytes[i]));
                    i += 1;
                }
                assert_eq!(steps, expected, "{text:?} from {start_run_at}");
            }
        }
    }

    #[test]
    fn whitespace_after_a_line_waits_and_skipping_stops_at_the_newline() {
        let mut framer = Framer::default();
        for &b in b"{}  \r" {
            framer.push(b);
        }
        assert_eq!(framer.push(b'\n'), Step::Dropped);
        assert_eq!(framer.push(b' '), Step::Waiting);
        framer.skip_line();
        assert_eq!(framer.push(b'{'), Step::Dropped);
        assert_eq!(framer.push(b'\n'), Step::Dropped);
        assert_eq!(framer.push(b'{'), Step::Inside);
        assert!(framer.in_document());
    }
}
