//! TOML input files (rig, LED target, calibration): parse, validate, and put each
//! problem on its line.

use std::path::Path;

use serde::de::DeserializeOwned;

/// One problem found in a TOML input file.
#[derive(Clone, Debug, PartialEq)]
pub struct FieldProblem {
    /// 1-based line in the file, where it can be located.
    pub line: Option<usize>,
    /// Field path, e.g. `cameras[17].usb.serial`.
    pub field: String,
    /// The camera the problem belongs to, where there is one.
    pub camera: Option<u16>,
    pub message: String,
}

impl FieldProblem {
    /// A problem not yet located on a line.
    pub fn new(field: impl Into<String>, camera: Option<u16>, message: impl Into<String>) -> FieldProblem {
        FieldProblem {
            line: None,
            field: field.into(),
            camera,
            message: message.into(),
        }
    }
}

/// Why a file's text was rejected; the caller adds the path and the kind of file.
pub(crate) enum Rejected {
    /// Not TOML of the expected shape.
    Parse {
        line: usize,
        column: usize,
        camera: Option<u16>,
        message: String,
    },
    /// Well-formed, but with these problems (lines set where they can be found).
    Invalid(Vec<FieldProblem>),
}

/// Which camera a 1-based line of the text belongs to.
pub(crate) type CameraAtLine = fn(&Locator<'_>, usize) -> Option<u16>;

/// Parses `text`, then validates it with `problems`, locating each problem's line.
pub(crate) fn parse_validated<T: DeserializeOwned>(
    text: &str,
    camera_at_line: CameraAtLine,
    problems: impl FnOnce(&T) -> Vec<FieldProblem>,
) -> Result<T, Rejected> {
    let locator = Locator::new(text);
    let value: T = toml::from_str(text).map_err(|e| {
        let (line, column) = locator.line_col(e.span().map(|s| s.start).unwrap_or(0));
        Rejected::Parse {
            line,
            column,
            camera: camera_at_line(&locator, line),
            message: e.message().trim().to_string(),
        }
    })?;
    let mut found = problems(&value);
    if found.is_empty() {
        return Ok(value);
    }
    locator.locate_all(&mut found);
    Err(Rejected::Invalid(found))
}

/// The problem for a `format_version` this build does not read, if it is one.
pub(crate) fn format_version_problem(found: u32, supported: u32) -> Option<FieldProblem> {
    (found != supported).then(|| {
        FieldProblem::new(
            "format_version",
            None,
            format!("format version {found} is not supported (this build reads {supported})"),
        )
    })
}

/// ` (camera N)`, or nothing.
pub(crate) fn camera_suffix(camera: Option<u16>) -> String {
    camera.map(|c| format!(" (camera {c})")).unwrap_or_default()
}

/// One line per problem: `  PATH:LINE: FIELD: camera N: MESSAGE`.
pub(crate) fn format_problems(path: &Path, problems: &[FieldProblem]) -> String {
    problems
        .iter()
        .map(|p| {
            let line = p.line.map(|l| format!(":{l}")).unwrap_or_default();
            let cam = p.camera.map(|c| format!(" camera {c}:")).unwrap_or_default();
            format!("  {}{line}: {}:{cam} {}", path.display(), p.field, p.message)
        })
        .collect::<Vec<_>>()
        .join("\n")
}

/// Maps byte offsets and field paths of a TOML file back to lines.
pub(crate) struct Locator<'a> {
    lines: Vec<&'a str>,
    line_starts: Vec<usize>,
}

impl<'a> Locator<'a> {
    pub(crate) fn new(text: &'a str) -> Self {
        let mut line_starts = vec![0];
        line_starts.extend(text.match_indices('\n').map(|(i, _)| i + 1));
        Locator {
            lines: text.lines().collect(),
            line_starts,
        }
    }

    /// 1-based (line, column) of a byte offset.
    pub(crate) fn line_col(&self, offset: usize) -> (usize, usize) {
        let line = self.line_starts.partition_point(|&s| s <= offset);
        (line, offset - self.line_starts[line - 1] + 1)
    }

    /// 1-based lines of the `[[section]]` headers.
    fn headers(&self, section: &str) -> Vec<usize> {
        let header = format!("[[{section}]]");
        self.lines
            .iter()
            .enumerate()
            .filter(|(_, l)| l.trim_start().starts_with(&header))
            .map(|(i, _)| i + 1)
            .collect()
    }

    /// The `[[cameras]]` entry a line falls in, by position (0 for the first).
    pub(crate) fn camera_index_at_line(&self, line: usize) -> Option<u16> {
        let n = self.headers("cameras").iter().filter(|&&h| h <= line).count();
        n.checked_sub(1).and_then(|i| u16::try_from(i).ok())
    }

    /// The `id` of the `[[cameras]]` entry a line falls in, if that entry's `id` reads.
    pub(crate) fn camera_id_at_line(&self, line: usize) -> Option<u16> {
        let start = *self.headers("cameras").iter().rev().find(|&&h| h <= line)?;
        self.lines[start..]
            .iter()
            .take_while(|l| !l.trim_start().starts_with('['))
            .find_map(|l| {
                let (key, value) = l.split_once('=')?;
                (key.trim() == "id").then(|| value.split('#').next()?.trim().parse().ok())?
            })
    }

    /// Sets the line of every problem whose field can be found.
    pub(crate) fn locate_all(&self, problems: &mut [FieldProblem]) {
        for p in problems {
            p.line = self.locate(&p.field);
        }
    }

    /// The line of a field path such as `cameras[3].usb.serial` or `radius_m`.
    pub(crate) fn locate(&self, field: &str) -> Option<usize> {
        let (range, rest) = match field.split_once('[') {
            Some((section, tail)) => {
                let (idx, rest) = tail.split_once(']')?;
                let idx: usize = idx.parse().ok()?;
                let headers = self.headers(section);
                let start = *headers.get(idx)?;
                let end = headers.get(idx + 1).copied().unwrap_or(self.lines.len() + 1);
                (start..end, rest.trim_start_matches('.'))
            }
            None => (1..self.lines.len() + 1, field),
        };
        let start = range.start;
        if rest.is_empty() {
            return Some(start);
        }
        // Find the deepest key of the path that appears, searching keys left to right.
        let mut found = None;
        let mut from = start;
        for key in rest.split('.') {
            let hit = (from..range.end).find(|&l| {
                let line = self.lines[l - 1];
                let t = line.trim_start();
                t.starts_with(&format!("{key} "))
                    || t.starts_with(&format!("{key}="))
                    || line.contains(&format!(" {key} ="))
                    || t == format!("[{key}]")
            });
            match hit {
                Some(l) => {
                    found = Some(l);
                    from = l;
                }
                None => break,
            }
        }
        found.or(Some(start))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TEXT: &str = "name = \"x\"\n\n[[cameras]]\nid = 7\nserial = \"a\"\n\n[[cameras]]\nid = 9\n";

    #[test]
    fn camera_of_a_line_by_position_and_by_id() {
        let l = Locator::new(TEXT);
        assert_eq!(l.camera_index_at_line(1), None);
        assert_eq!(l.camera_index_at_line(5), Some(0));
        assert_eq!(l.camera_index_at_line(8), Some(1));
        assert_eq!(l.camera_id_at_line(1), None);
        assert_eq!(l.camera_id_at_line(5), Some(7));
        assert_eq!(l.camera_id_at_line(8), Some(9));
    }

    #[test]
    fn fields_are_located() {
        let l = Locator::new(TEXT);
        assert_eq!(l.locate("name"), Some(1));
        assert_eq!(l.locate("cameras[0].serial"), Some(5));
        assert_eq!(l.locate("cameras[1]"), Some(7));
        assert_eq!(l.locate("cameras[1].id"), Some(8));
        assert_eq!(l.locate("cameras[2].id"), None);
        assert_eq!(l.line_col(TEXT.find("serial").unwrap()), (5, 1));
    }
}
