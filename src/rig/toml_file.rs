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

/// `:LINE:COLUMN`, or nothing: what follows the file name in a semantic error.
pub(crate) fn line_col_suffix(at: Option<(usize, usize)>) -> String {
    at.map(|(line, column)| format!(":{line}:{column}"))
        .unwrap_or_default()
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
    text: &'a str,
    lines: Vec<&'a str>,
    line_starts: Vec<usize>,
}

impl<'a> Locator<'a> {
    pub(crate) fn new(text: &'a str) -> Self {
        let mut line_starts = vec![0];
        line_starts.extend(text.match_indices('\n').map(|(i, _)| i + 1));
        Locator {
            text,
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
        let Ok(root) = toml::de::DeTable::parse(self.text) else {
            return;
        };
        for p in problems {
            p.line = field_offset(root.get_ref(), &p.field).map(|o| self.line_col(o).0);
        }
    }

    /// The line of a field path such as `cameras[3].usb.serial` or `radius_m`.
    pub(crate) fn locate(&self, field: &str) -> Option<usize> {
        self.locate_at(field).map(|(line, _)| line)
    }

    /// 1-based (line, column) of a field path such as `backend.resolution` or
    /// `lobes[2].m`: the key's own position, else that of the deepest table or key of
    /// the path that the text has (a `[[lobes]]` entry's header); `None` if not even
    /// the first key is there, or the text is not TOML.
    pub(crate) fn locate_at(&self, field: &str) -> Option<(usize, usize)> {
        let root = toml::de::DeTable::parse(self.text).ok()?;
        field_offset(root.get_ref(), field).map(|o| self.line_col(o))
    }
}

/// The byte offset of a field path in a parsed document, by the parser's spans (see
/// [`Locator::locate_at`]). An array index the text lacks gives `None`.
fn field_offset(root: &toml::de::DeTable<'_>, field: &str) -> Option<usize> {
    use toml::de::DeValue;
    let mut table = root;
    let mut found = None;
    for part in field.split('.') {
        let (key, indices) = part.split_once('[').map_or((part, ""), |(k, rest)| (k, rest));
        let Some((k, mut value)) = table.get_key_value(key) else {
            return found;
        };
        found = Some(k.span().start);
        for index in indices.split('[') {
            let Some(i) = index.strip_suffix(']').and_then(|i| i.parse::<usize>().ok()) else {
                continue;
            };
            let DeValue::Array(items) = value.get_ref() else {
                return None;
            };
            value = items.get(i)?;
            found = Some(value.span().start);
        }
        match value.get_ref() {
            DeValue::Table(t) => table = t,
            _ => return found,
        }
    }
    found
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

    #[test]
    fn nested_fields_are_located_by_their_key_or_table_header() {
        let text = "a = 1\n[backend]\nkind = \"sim\"\n  resolution = [1, 2]\n\n\
                    [[lobes]]\nm = 1\n[[lobes]]\nk_s = 2\n[[lobes.iso]]\ngain = 1\n";
        let l = Locator::new(text);
        assert_eq!(l.locate_at("backend.resolution"), Some((4, 3)));
        // Absent key: the header of its table; absent table or entry: nothing.
        assert_eq!(l.locate_at("backend.supersample"), Some((2, 2)));
        assert_eq!(l.locate_at("lobes[1].m"), Some((8, 1)));
        assert_eq!(l.locate_at("lobes[0].m"), Some((7, 1)));
        assert_eq!(l.locate_at("lobes[1].iso[0].gain"), Some((11, 1)));
        assert_eq!(l.locate_at("lobes[2].m"), None);
        assert_eq!(l.locate_at("flakes.coverage"), None);
        assert_eq!(Locator::new("a = [").locate_at("a"), None);
    }
}
