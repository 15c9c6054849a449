//! Point-cloud files: XYZ text, CSV (header optional) and PLY (ascii, binary
//! little- and big-endian). Coordinates are µm. Every error names the file, the
//! line or byte offset, and the problem.

use std::io::Write;
use std::path::Path;

use super::cloud_error::check_point;
pub use super::cloud_error::{CloudIoError, MAX_ABS_COORDINATE};
use crate::io_util::write_atomically;

/// The file formats, chosen from the extension when reading or writing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CloudFormat {
    /// `x y z` per line, whitespace-separated; extra columns are ignored.
    Xyz,
    /// Comma-separated; a header, if present, names the `x`, `y`, `z` columns.
    Csv,
    PlyAscii,
    PlyBinary,
}

impl CloudFormat {
    /// The format for a path's extension (`.xyz`, `.txt`, `.pts`, `.csv`, `.ply`).
    /// PLY is binary when written; when read, the header decides.
    pub fn from_path(path: &Path) -> Result<Self, CloudIoError> {
        let ext = path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("xyz" | "txt" | "pts") => Ok(Self::Xyz),
            Some("csv") => Ok(Self::Csv),
            Some("ply") => Ok(Self::PlyBinary),
            _ => Err(CloudIoError::File {
                path: path.to_owned(),
                message: "unknown point-cloud extension: expected .ply, .xyz, .txt, .pts, .csv, .e57 (or .stl to read a mesh's vertices)".into(),
            }),
        }
    }
}

/// A cloud as read: its points and, where the file gives them (a PLY with
/// `nx`, `ny`, `nz` vertex properties), one normal per point.
#[derive(Debug, Clone, Default)]
pub struct Cloud {
    pub points: Vec<[f64; 3]>,
    pub normals: Option<Vec<[f64; 3]>>,
}

/// Reads a point cloud; the format comes from the extension (and the PLY header).
pub fn read_cloud(path: &Path) -> Result<Vec<[f64; 3]>, CloudIoError> {
    read_cloud_with_normals(path).map(|c| c.points)
}

/// Reads a point cloud with its normals where the file has them.
pub fn read_cloud_with_normals(path: &Path) -> Result<Cloud, CloudIoError> {
    let is_stl = path.extension().is_some_and(|e| e.eq_ignore_ascii_case("stl"));
    if path.extension().is_some_and(|e| e.eq_ignore_ascii_case("e57")) {
        let points = super::e57_io::e57_points(path)?;
        return if points.is_empty() {
            Err(Reader { path }.file("the E57 file holds no valid points"))
        } else {
            Ok(Cloud { points, normals: None })
        };
    }
    let format = if is_stl { CloudFormat::PlyBinary } else { CloudFormat::from_path(path)? };
    let bytes = std::fs::read(path).map_err(|source| CloudIoError::Io { path: path.to_owned(), source })?;
    let reader = Reader { path };
    if is_stl {
        // A meshed scan: its vertices are the cloud.
        let points = super::stl::stl_vertices(path, &bytes)?;
        return if points.is_empty() {
            Err(reader.file("the mesh has no vertices"))
        } else {
            Ok(Cloud { points, normals: None })
        };
    }
    let cloud = match format {
        CloudFormat::Xyz => Cloud { points: reader.text(&bytes, Delimiter::Whitespace)?, normals: None },
        CloudFormat::Csv => Cloud { points: reader.text(&bytes, Delimiter::Comma)?, normals: None },
        CloudFormat::PlyAscii | CloudFormat::PlyBinary => reader.ply(&bytes)?,
    };
    if cloud.points.is_empty() {
        return Err(reader.file("the file holds no points"));
    }
    Ok(cloud)
}

/// Writes a point cloud atomically in `format`.
pub fn write_cloud(path: &Path, points: &[[f64; 3]], format: CloudFormat) -> Result<(), CloudIoError> {
    write_atomically(path, |out| match format {
        CloudFormat::Xyz => points.iter().try_for_each(|[x, y, z]| writeln!(out, "{x} {y} {z}")),
        CloudFormat::Csv => {
            writeln!(out, "x,y,z")?;
            points.iter().try_for_each(|[x, y, z]| writeln!(out, "{x},{y},{z}"))
        }
        CloudFormat::PlyAscii | CloudFormat::PlyBinary => {
            let encoding = if format == CloudFormat::PlyAscii { "ascii" } else { "binary_little_endian" };
            write!(
                out,
                "ply\nformat {encoding} 1.0\ncomment tgv-twin point cloud, units: micrometres\n\
                 element vertex {}\nproperty double x\nproperty double y\nproperty double z\nend_header\n",
                points.len()
            )?;
            if format == CloudFormat::PlyAscii {
                points.iter().try_for_each(|[x, y, z]| writeln!(out, "{x} {y} {z}"))
            } else {
                let mut buf = Vec::with_capacity(points.len() * 24);
                for p in points {
                    for c in p {
                        buf.extend_from_slice(&c.to_le_bytes());
                    }
                }
                out.write_all(&buf)
            }
        }
    })
    .map_err(|source| CloudIoError::Io { path: path.to_owned(), source })
}

#[derive(Clone, Copy, PartialEq)]
enum Delimiter {
    Whitespace,
    Comma,
}

/// Parsing state shared by the formats: the path, for error messages.
struct Reader<'a> {
    path: &'a Path,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => Self::I8,
            "uchar" | "uint8" => Self::U8,
            "short" | "int16" => Self::I16,
            "ushort" | "uint16" => Self::U16,
            "int" | "int32" => Self::I32,
            "uint" | "uint32" => Self::U32,
            "float" | "float32" => Self::F32,
            "double" | "float64" => Self::F64,
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Self::I8 | Self::U8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::U32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }

    /// Decodes one value; `bytes` holds exactly `size()` bytes.
    fn decode(self, bytes: &[u8], big_endian: bool) -> f64 {
        macro_rules! num {
            ($t:ty) => {{
                let arr = bytes.try_into().expect("slice of the scalar's size");
                (if big_endian { <$t>::from_be_bytes(arr) } else { <$t>::from_le_bytes(arr) }) as f64
            }};
        }
        match self {
            Self::I8 => bytes[0] as i8 as f64,
            Self::U8 => bytes[0] as f64,
            Self::I16 => num!(i16),
            Self::U16 => num!(u16),
            Self::I32 => num!(i32),
            Self::U32 => num!(u32),
            Self::F32 => num!(f32),
            Self::F64 => num!(f64),
        }
    }
}

#[derive(Debug)]
enum Property {
    Scalar(Scalar, String),
    List { count: Scalar, item: Scalar },
}

#[derive(Debug)]
struct Element {
    name: String,
    count: usize,
    properties: Vec<Property>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum PlyEncoding {
    Ascii,
    Binary { big_endian: bool },
}

/// Where a PLY file's vertices are, as its header says: the data's start,
/// the elements, which of them holds the vertices, and the vertex
/// properties read (x, y, z, then nx, ny, nz where all three are there).
#[derive(Clone, Copy)]
struct VertexLayout<'h> {
    data_start: usize,
    elements: &'h [Element],
    vertex_index: usize,
    columns: &'h [usize],
}

impl VertexLayout<'_> {
    /// Only a vertex element last in the file lets us tell a lying count
    /// from data that simply goes on with faces.
    fn vertex_is_last(&self) -> bool {
        self.vertex_index + 1 == self.elements.len()
    }
}

/// A PLY file's vertices as they are read: the points, and the normals
/// when the header declares all three of `nx`, `ny`, `nz`. Filled row by
/// row, with no intermediate table of rows.
struct Vertices {
    points: Vec<[f64; 3]>,
    normals: Option<Vec<[f64; 3]>>,
}

impl Vertices {
    fn with_capacity(count: usize, with_normals: bool) -> Self {
        Self { points: Vec::with_capacity(count), normals: with_normals.then(|| Vec::with_capacity(count)) }
    }

    /// Adds a row (x, y, z, then the normal when read), the point checked as
    /// `check_point` does and the normal finite.
    fn push(&mut self, row: &[f64; 6], locate: impl Fn(String) -> CloudIoError) -> Result<(), CloudIoError> {
        self.points.push(check_point([row[0], row[1], row[2]], &locate)?);
        if let Some(normals) = &mut self.normals {
            if let Some((axis, v)) = ["nx", "ny", "nz"].iter().zip(&row[3..]).find(|(_, v)| !v.is_finite()) {
                return Err(locate(format!("{axis} is {v}: normals must be finite")));
            }
            normals.push([row[3], row[4], row[5]]);
        }
        Ok(())
    }
}

impl Reader<'_> {
    fn line(&self, line: usize, message: impl Into<String>) -> CloudIoError {
        CloudIoError::Line { path: self.path.to_owned(), line, message: message.into() }
    }

    fn byte(&self, offset: usize, message: impl Into<String>) -> CloudIoError {
        CloudIoError::Byte { path: self.path.to_owned(), offset, message: message.into() }
    }

    fn file(&self, message: impl Into<String>) -> CloudIoError {
        CloudIoError::file(self.path, message)
    }

    fn utf8<'b>(&self, bytes: &'b [u8]) -> Result<&'b str, CloudIoError> {
        std::str::from_utf8(bytes)
            .map_err(|e| self.byte(e.valid_up_to(), "not UTF-8 text: is this a binary file?"))
    }

    fn text(&self, bytes: &[u8], delimiter: Delimiter) -> Result<Vec<[f64; 3]>, CloudIoError> {
        let text = self.utf8(bytes)?;
        let mut points = Vec::with_capacity(bytes.len() / 30);
        let mut columns: Option<(usize, [usize; 3], usize)> = None; // (count, xyz indices, first line)
        let mut fields: Vec<&str> = Vec::with_capacity(8);
        for (i, raw) in text.lines().enumerate() {
            let number = i + 1;
            let line = raw.trim();
            if line.is_empty() || line.starts_with('#') || line.starts_with("//") {
                continue;
            }
            fields.clear();
            match delimiter {
                Delimiter::Whitespace => fields.extend(line.split_ascii_whitespace()),
                Delimiter::Comma => fields.extend(line.split(',').map(str::trim)),
            }
            let (count, xyz, first) = match columns {
                Some(c) => c,
                None => {
                    let is_header = fields.iter().any(|f| f.parse::<f64>().is_err());
                    if is_header && delimiter == Delimiter::Comma {
                        columns = Some((fields.len(), self.csv_header(&fields, number)?, number));
                        continue;
                    }
                    if fields.len() < 3 {
                        return Err(self
                            .line(number, format!("{} columns, expected at least 3 (x y z)", fields.len())));
                    }
                    let c = (fields.len(), [0, 1, 2], number);
                    columns = Some(c);
                    c
                }
            };
            if fields.len() != count {
                return Err(self
                    .line(number, format!("{} columns, expected {count} as on line {first}", fields.len())));
            }
            let mut p = [0.0; 3];
            for (axis, &col) in xyz.iter().enumerate() {
                let field = fields[col];
                p[axis] = field.parse().map_err(|_| {
                    self.line(number, format!("column {}: '{field}' is not a number", col + 1))
                })?;
            }
            points.push(check_point(p, |m| self.line(number, m))?);
        }
        Ok(points)
    }

    fn csv_header(&self, fields: &[&str], line: usize) -> Result<[usize; 3], CloudIoError> {
        let find = |axis: &str| {
            fields.iter().position(|f| f.trim_matches('"').eq_ignore_ascii_case(axis)).ok_or_else(|| {
                self.line(line, format!("header has no '{axis}' column (found: {})", fields.join(", ")))
            })
        };
        Ok([find("x")?, find("y")?, find("z")?])
    }

    /// Parses the header; returns the encoding, the elements and where the data starts.
    fn ply_header(&self, bytes: &[u8]) -> Result<(PlyEncoding, Vec<Element>, usize), CloudIoError> {
        let mut offset = 0;
        let mut number = 0;
        let mut encoding = None;
        let mut elements: Vec<Element> = Vec::new();
        loop {
            number += 1;
            let end = bytes[offset..]
                .iter()
                .position(|&b| b == b'\n')
                .ok_or_else(|| self.line(number, "the PLY header has no end_header line"))?;
            let raw = &bytes[offset..offset + end];
            offset += end + 1;
            let line =
                std::str::from_utf8(raw).map_err(|_| self.line(number, "the PLY header is not text"))?.trim();
            let words: Vec<&str> = line.split_ascii_whitespace().collect();
            match words.as_slice() {
                ["ply"] if number == 1 => {}
                _ if number == 1 => return Err(self.line(1, "not a PLY file: the first line must be 'ply'")),
                ["format", kind, _version] => {
                    encoding = Some(match *kind {
                        "ascii" => PlyEncoding::Ascii,
                        "binary_little_endian" => PlyEncoding::Binary { big_endian: false },
                        "binary_big_endian" => PlyEncoding::Binary { big_endian: true },
                        other => return Err(self.line(number, format!("unknown PLY format '{other}'"))),
                    })
                }
                ["comment", ..] | ["obj_info", ..] | [] => {}
                ["element", name, count] => elements.push(Element {
                    name: name.to_string(),
                    count: count.parse().map_err(|_| {
                        self.line(number, format!("element count '{count}' is not a whole number"))
                    })?,
                    properties: Vec::new(),
                }),
                ["property", "list", count, item, _name] => {
                    let (count, item) = (self.scalar(count, number)?, self.scalar(item, number)?);
                    self.current(&mut elements, number)?.properties.push(Property::List { count, item });
                }
                ["property", ty, name] => {
                    let ty = self.scalar(ty, number)?;
                    self.current(&mut elements, number)?
                        .properties
                        .push(Property::Scalar(ty, name.to_string()));
                }
                ["end_header"] => break,
                _ => return Err(self.line(number, format!("unexpected PLY header line '{line}'"))),
            }
        }
        let encoding = encoding.ok_or_else(|| self.file("the PLY header has no format line"))?;
        Ok((encoding, elements, offset))
    }

    fn scalar(&self, name: &str, line: usize) -> Result<Scalar, CloudIoError> {
        Scalar::parse(name).ok_or_else(|| self.line(line, format!("unknown PLY property type '{name}'")))
    }

    fn current<'e>(&self, elements: &'e mut [Element], line: usize) -> Result<&'e mut Element, CloudIoError> {
        elements.last_mut().ok_or_else(|| self.line(line, "a property before any element"))
    }

    fn ply(&self, bytes: &[u8]) -> Result<Cloud, CloudIoError> {
        let (encoding, elements, data_start) = self.ply_header(bytes)?;
        let vertex_index = elements
            .iter()
            .position(|e| e.name == "vertex")
            .ok_or_else(|| self.file("the PLY header declares no vertex element"))?;
        let vertex = &elements[vertex_index];
        let column = |wanted: &str| {
            vertex.properties.iter().position(|p| matches!(p, Property::Scalar(_, name) if name == wanted))
        };
        let mut columns = Vec::with_capacity(6);
        for axis in ["x", "y", "z"] {
            columns.push(
                column(axis)
                    .ok_or_else(|| self.file(format!("the vertex element has no '{axis}' property")))?,
            );
        }
        // Normals count only when all three are there.
        let normals: Vec<usize> = ["nx", "ny", "nz"].iter().filter_map(|n| column(n)).collect();
        if normals.len() == 3 {
            columns.extend(normals);
        }
        let layout = VertexLayout { data_start, elements: &elements, vertex_index, columns: &columns };
        let mut vertices = Vertices::with_capacity(vertex.count.min(bytes.len()), columns.len() == 6);
        match encoding {
            PlyEncoding::Ascii => self.ply_ascii(bytes, &layout, &mut vertices),
            PlyEncoding::Binary { big_endian } => self.ply_binary(bytes, &layout, big_endian, &mut vertices),
        }?;
        Ok(Cloud { points: vertices.points, normals: vertices.normals })
    }

    fn ply_ascii(
        &self,
        bytes: &[u8],
        layout: &VertexLayout,
        vertices: &mut Vertices,
    ) -> Result<(), CloudIoError> {
        let VertexLayout { data_start, elements, vertex_index, columns } = *layout;
        let vertex_is_last = layout.vertex_is_last();
        let header_lines = bytes[..data_start].iter().filter(|&&b| b == b'\n').count();
        let text = self.utf8(&bytes[data_start..])?;
        let mut lines = text
            .lines()
            .enumerate()
            .map(|(i, l)| (header_lines + i + 1, l.trim()))
            .filter(|(_, l)| !l.is_empty());
        for (index, element) in elements.iter().enumerate().take(vertex_index + 1) {
            for row in 0..element.count {
                let (number, line) = lines.next().ok_or_else(|| {
                    self.file(format!(
                        "the file ends at {} {row} of the {} the header declares",
                        element.name, element.count
                    ))
                })?;
                if index != vertex_index {
                    continue;
                }
                let fields: Vec<&str> = line.split_ascii_whitespace().collect();
                if fields.len() != element.properties.len() {
                    return Err(self.line(
                        number,
                        format!(
                            "{} values, expected {} vertex properties",
                            fields.len(),
                            element.properties.len()
                        ),
                    ));
                }
                let mut row = [0.0; 6];
                for (value, &col) in row.iter_mut().zip(columns) {
                    *value = fields[col]
                        .parse()
                        .map_err(|_| self.line(number, format!("'{}' is not a number", fields[col])))?;
                }
                vertices.push(&row, |m| self.line(number, m))?;
            }
        }
        if vertex_is_last {
            if let Some((number, _)) = lines.next() {
                return Err(self.line(
                    number,
                    format!(
                        "data continues after the {} vertices the header declares",
                        elements[vertex_index].count
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The byte offset after the elements before the vertices, skipped row
    /// by row (lists vary in size).
    fn skip_elements(
        &self,
        bytes: &[u8],
        mut offset: usize,
        elements: &[Element],
        big_endian: bool,
    ) -> Result<usize, CloudIoError> {
        for element in elements {
            for row in 0..element.count {
                for prop in &element.properties {
                    let step = match prop {
                        Property::Scalar(s, _) => s.size(),
                        Property::List { count, item } => {
                            let head = bytes
                                .get(offset..offset + count.size())
                                .ok_or_else(|| self.truncated(offset, &format!("{} {row}", element.name)))?;
                            count.size() + count.decode(head, big_endian) as usize * item.size()
                        }
                    };
                    offset += step;
                }
                if offset > bytes.len() {
                    return Err(self.truncated(bytes.len(), &format!("{} {row}", element.name)));
                }
            }
        }
        Ok(offset)
    }

    /// The file ended before `what` did.
    fn truncated(&self, offset: usize, what: &str) -> CloudIoError {
        self.byte(
            offset,
            format!("the file ends inside {what}: truncated, or the header's count is too large"),
        )
    }

    fn ply_binary(
        &self,
        bytes: &[u8],
        layout: &VertexLayout,
        big_endian: bool,
        vertices: &mut Vertices,
    ) -> Result<(), CloudIoError> {
        let VertexLayout { data_start, elements, vertex_index, columns } = *layout;
        let vertex_is_last = layout.vertex_is_last();
        let offset = self.skip_elements(bytes, data_start, &elements[..vertex_index], big_endian)?;
        let vertex = &elements[vertex_index];
        let mut fields = Vec::with_capacity(columns.len());
        let mut stride = 0;
        for (i, prop) in vertex.properties.iter().enumerate() {
            match prop {
                Property::Scalar(s, _) => {
                    if let Some(slot) = columns.iter().position(|&c| c == i) {
                        fields.push((slot, stride, *s));
                    }
                    stride += s.size();
                }
                Property::List { .. } => {
                    return Err(self.file("list properties on vertices are not supported"))
                }
            }
        }
        let needed = vertex.count.saturating_mul(stride);
        if bytes.len() - offset < needed {
            let complete = (bytes.len() - offset) / stride.max(1);
            return Err(self.truncated(
                bytes.len(),
                &format!("vertex {complete} of the {} the header declares", vertex.count),
            ));
        }
        let data = &bytes[offset..offset + needed];
        for (row, chunk) in data.chunks_exact(stride.max(1)).enumerate() {
            let mut values = [0.0; 6];
            for &(slot, at, scalar) in &fields {
                values[slot] = scalar.decode(&chunk[at..at + scalar.size()], big_endian);
            }
            let row_offset = offset + row * stride;
            vertices.push(&values, |m| self.byte(row_offset, format!("vertex {row}: {m}")))?;
        }
        let end = offset + needed;
        if vertex_is_last && end < bytes.len() {
            return Err(self.byte(
                end,
                format!(
                    "{} bytes follow the {} vertices the header declares",
                    bytes.len() - end,
                    vertex.count
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scalars_decode_both_endiannesses() {
        assert_eq!(Scalar::I16.decode(&(-3i16).to_be_bytes(), true), -3.0);
        assert_eq!(Scalar::F32.decode(&1.5f32.to_le_bytes(), false), 1.5);
        assert_eq!(Scalar::U8.decode(&[200], false), 200.0);
    }
}
