//! LAS/LAZ 1.0–1.4, all point formats, through the `las` crate (LAZ via `laz-rs`).
//!
//! Headers come from untrusted uploads, and the readers below them reserve memory from what a
//! header declares (a 28 KB LAZ can declare 4·10⁹ points; an EVLR can declare 2⁶⁴ bytes; a
//! chunk table 4·10⁹ chunks). So every file is first walked with bounded reads only
//! ([`check`]): counts against the file size and the format's bytes per point, the VLR and
//! EVLR chain inside the file, the LAZ chunk table against the point count. Only a file that
//! passes is handed to the `las` crate, and points are then read by chunks up to a limit the
//! caller sets (the job's memory budget), never by the declared count.
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::Path;

use las::Reader;
use serde::{Deserialize, Serialize};

use crate::cloud::{Cloud, Window, local};
use crate::error::{Error, Result};

const CHUNK: u64 = 1 << 20;

/// Smallest record of each point format 0–10 (bytes; LAS 1.4 R15).
const MIN_RECORD: [u16; 11] = [20, 28, 26, 34, 57, 63, 30, 36, 38, 59, 67];
/// Real scans do not compress below this (LAZ gives 2–6 bytes per point on forest scans); a
/// file declaring more points than this allows is a decompression bomb or a broken header.
const LAZ_MIN_BYTES_PER_POINT: f64 = 0.2;
/// More chunks than any real file has (16 M chunks of 50 000 points = 8·10¹¹ points).
const MAX_CHUNKS: u64 = 1 << 24;
/// More points in one chunk than any writer uses (LASzip writes 50 000): the decoder reserves
/// a chunk's worth of memory up front.
const MAX_CHUNK_POINTS: u64 = 10_000_000;
/// Offsets beyond this (m) are no coordinate system on Earth.
const MAX_OFFSET: f64 = 1e9;

/// Header facts checked before a scan is accepted.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ScanInfo {
    /// `las` (LAS or LAZ), `ply` or `ascii`.
    #[serde(default = "las_name")]
    pub format: String,
    /// LAS version (empty for other formats).
    pub version: String,
    pub point_format: u8,
    pub compressed: bool,
    pub point_count: u64,
    pub bounds_min: [f64; 3],
    pub bounds_max: [f64; 3],
    pub scale: [f64; 3],
    pub offset: [f64; 3],
    /// EPSG code of the horizontal CRS when the file carries GeoTIFF keys or a WKT record.
    pub epsg: Option<u16>,
    pub has_wkt: bool,
}

fn las_name() -> String {
    super::CloudFormat::Las.name().into()
}

fn bad(msg: impl Into<String>) -> Error {
    Error::Format(msg.into())
}

/// What the bounded walk of a file established.
#[derive(Debug)]
struct Checked {
    count: u64,
    record_length: u16,
    compressed: bool,
}

/// Parses and checks the header, VLRs, EVLRs and (LAZ) chunk table of a file.
pub(crate) fn inspect(path: &Path) -> Result<ScanInfo> {
    let file =
        std::fs::File::open(path).map_err(|e| Error::Format(format!("{}: {e}", path.display())))?;
    inspect_reader(BufReader::new(file))
}

/// [`inspect`] on any seekable source (an upload, a fuzzer's bytes).
pub fn inspect_reader<R: Read + Seek + Send + Sync + 'static>(mut r: R) -> Result<ScanInfo> {
    let checked = check(&mut r)?;
    r.seek(SeekFrom::Start(0))?;
    let reader = Reader::new(r).map_err(|e| bad(format!("not a readable LAS/LAZ file: {e}")))?;
    let h = reader.header();
    let b = h.bounds();
    let t = h.transforms();
    Ok(ScanInfo {
        format: las_name(),
        version: format!("{}.{}", h.version().major, h.version().minor),
        point_format: h.point_format().to_u8().unwrap_or(255),
        compressed: checked.compressed,
        point_count: checked.count,
        bounds_min: [b.min.x, b.min.y, b.min.z],
        bounds_max: [b.max.x, b.max.y, b.max.z],
        scale: [t.x.scale, t.y.scale, t.z.scale],
        offset: [t.x.offset, t.y.offset, t.z.offset],
        epsg: h
            .get_geotiff_crs()
            .ok()
            .flatten()
            .and_then(|c| {
                c.get_projected_crs_geo_key_value()
                    .or_else(|| c.get_geodetic_crs_geo_key_value())
            })
            .or_else(|| {
                h.get_wkt_crs_bytes()
                    .and_then(|w| crate::crs::epsg_of_wkt(&String::from_utf8_lossy(w)))
            }),
        has_wkt: h.has_wkt_crs(),
    })
}

/// The bounded walk: nothing here allocates more than the file holds.
fn check<R: Read + Seek>(r: &mut R) -> Result<Checked> {
    let size = r.seek(SeekFrom::End(0))?;
    r.seek(SeekFrom::Start(0))?;
    let h = las::raw::Header::read_from(&mut *r)
        .map_err(|e| bad(format!("not a readable LAS/LAZ file: {e}")))?;
    let v = h.version;
    if v.major != 1 || v.minor > 4 {
        return Err(bad(format!(
            "LAS version {}.{} is not 1.0–1.4",
            v.major, v.minor
        )));
    }
    if h.header_size < v.header_size() {
        return Err(bad(format!(
            "header size {} is below the {} bytes of a LAS {}.{} header",
            h.header_size,
            v.header_size(),
            v.major,
            v.minor
        )));
    }
    let offset_to_points = u64::from(h.offset_to_point_data);
    if offset_to_points < u64::from(h.header_size) || offset_to_points > size {
        return Err(bad(format!(
            "offset to point data {offset_to_points} lies outside the file ({size} bytes) or inside the header"
        )));
    }
    let compressed = h.point_data_record_format & 0x80 != 0;
    let format = h.point_data_record_format & 0x3f;
    let min = *MIN_RECORD.get(format as usize).ok_or_else(|| {
        bad(format!(
            "point format {} is not 0–10 (or 128–138 compressed)",
            h.point_data_record_format
        ))
    })?;
    if h.point_data_record_length < min {
        return Err(bad(format!(
            "record length {} is below the {min} bytes of point format {format}",
            h.point_data_record_length
        )));
    }
    let count = point_count(&h)?;
    check_transforms(&h)?;
    let vlrs = walk_vlrs(
        r,
        u64::from(h.header_size),
        u64::from(h.number_of_variable_length_records),
        offset_to_points,
    )?;
    if let Some(e) = &h.evlr {
        walk_evlrs(r, e.start_of_first_evlr, u64::from(e.number_of_evlrs), size)?;
    }
    let record = u64::from(h.point_data_record_length);
    if compressed {
        let laz = vlrs
            .laszip
            .ok_or_else(|| bad("compressed point format without a laszip VLR"))?;
        check_chunks(r, &laz, count, offset_to_points, size, record)?;
    } else {
        let need = count
            .checked_mul(record)
            .and_then(|b| b.checked_add(offset_to_points))
            .ok_or_else(|| {
                bad(format!(
                    "{count} points of {record} bytes overflow a file size"
                ))
            })?;
        if size < need {
            return Err(bad(format!(
                "truncated: header declares {count} points ({need} bytes), file has {size} bytes"
            )));
        }
    }
    Ok(Checked {
        count,
        record_length: h.point_data_record_length,
        compressed,
    })
}

/// The point count, with the LAS 1.4 legacy and 64-bit fields reconciled.
fn point_count(h: &las::raw::Header) -> Result<u64> {
    let legacy = u64::from(h.number_of_point_records);
    let count = match h.large_file {
        Some(lf) if lf.number_of_point_records > 0 => {
            if legacy != 0 && legacy != lf.number_of_point_records {
                return Err(bad(format!(
                    "legacy point count {legacy} disagrees with the 64-bit count {}; repair the header",
                    lf.number_of_point_records
                )));
            }
            lf.number_of_point_records
        }
        _ => legacy,
    };
    if count == 0 {
        return Err(bad("the header declares zero points"));
    }
    if count > i64::MAX as u64 {
        return Err(bad(format!("point count {count} is beyond any file")));
    }
    Ok(count)
}

fn check_transforms(h: &las::raw::Header) -> Result<()> {
    let scale = [h.x_scale_factor, h.y_scale_factor, h.z_scale_factor];
    let offset = [h.x_offset, h.y_offset, h.z_offset];
    if scale
        .iter()
        .any(|s| !(s.is_finite() && *s >= 1e-9 && *s <= 1.0))
    {
        return Err(bad(format!(
            "scale factors {scale:?} must lie within 1e-9..1 m"
        )));
    }
    if offset
        .iter()
        .any(|o| !(o.is_finite() && o.abs() <= MAX_OFFSET))
    {
        return Err(bad(format!(
            "offsets {offset:?} must be finite and within ±1e9 m"
        )));
    }
    let bounds = [(h.min_x, h.max_x), (h.min_y, h.max_y), (h.min_z, h.max_z)];
    for (a, (lo, hi)) in bounds.iter().enumerate() {
        if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
            return Err(bad(
                "header bounds are invalid (not finite, or min above max)",
            ));
        }
        // Coordinates are i32 multiples of the scale around the offset.
        let reach = 2_147_483_647.0 * scale[a];
        if (lo - offset[a]).abs() > reach * 1.001 || (hi - offset[a]).abs() > reach * 1.001 {
            return Err(bad(format!(
                "header bounds {lo}..{hi} cannot be stored with scale {} around offset {}",
                scale[a], offset[a]
            )));
        }
    }
    Ok(())
}

#[derive(Default)]
struct Vlrs {
    laszip: Option<laz::LazVlr>,
}

/// Walks the VLR chain between the header and the point data; the laszip VLR is parsed.
fn walk_vlrs<R: Read + Seek>(r: &mut R, start: u64, n: u64, end: u64) -> Result<Vlrs> {
    let mut at = start;
    let mut out = Vlrs::default();
    for k in 0..n {
        if at + 54 > end {
            return Err(bad(format!(
                "VLR {k} of {n} runs past the start of the point data"
            )));
        }
        r.seek(SeekFrom::Start(at))?;
        let mut head = [0u8; 54];
        r.read_exact(&mut head)?;
        let len = u64::from(u16::from_le_bytes([head[20], head[21]]));
        if at + 54 + len > end {
            return Err(bad(format!(
                "VLR {k} of {n} runs past the start of the point data"
            )));
        }
        let user = String::from_utf8_lossy(&head[2..18])
            .trim_end_matches('\0')
            .to_string();
        let record = u16::from_le_bytes([head[18], head[19]]);
        if user == laz::LazVlr::USER_ID && record == laz::LazVlr::RECORD_ID {
            let mut data = vec![0u8; len as usize];
            r.read_exact(&mut data)?;
            out.laszip =
                Some(laz::LazVlr::from_buffer(&data).map_err(|e| bad(format!("laszip VLR: {e}")))?);
        }
        at += 54 + len;
    }
    Ok(out)
}

/// Walks the extended VLRs (64-bit lengths) and checks each lies inside the file.
fn walk_evlrs<R: Read + Seek>(r: &mut R, start: u64, n: u64, size: u64) -> Result<()> {
    let mut at = start;
    for k in 0..n {
        let head_end = at
            .checked_add(60)
            .filter(|e| *e <= size)
            .ok_or_else(|| bad(format!("EVLR {k} of {n} lies outside the file")))?;
        r.seek(SeekFrom::Start(at + 20))?;
        let mut len = [0u8; 8];
        r.read_exact(&mut len)?;
        let len = u64::from_le_bytes(len);
        at = head_end
            .checked_add(len)
            .filter(|e| *e <= size)
            .ok_or_else(|| {
                bad(format!(
                    "EVLR {k} of {n} declares {len} bytes, past the end of the file"
                ))
            })?;
    }
    Ok(())
}

/// The LAZ chunk table must exist, hold a plausible number of chunks, and account for exactly
/// the declared points within the file's bytes.
fn check_chunks<R: Read + Seek>(
    r: &mut R,
    vlr: &laz::LazVlr,
    count: u64,
    data: u64,
    size: u64,
    record: u64,
) -> Result<()> {
    let per_point = (size - data) as f64 / count as f64;
    if per_point < LAZ_MIN_BYTES_PER_POINT {
        return Err(bad(format!(
            "declares {count} points in {} compressed bytes ({per_point:.2e} bytes a point): no real scan compresses that far",
            size - data
        )));
    }
    if size < data + 8 {
        return Err(bad("LAZ file ends before its chunk table offset"));
    }
    let table = table_offset(r, data, size)?;
    let chunks = chunk_count(r, vlr, table, (count, data, size, record))?;
    r.seek(SeekFrom::Start(table))?;
    let entries = laz::laszip::ChunkTable::read(r, vlr.uses_variable_size_chunks())
        .map_err(|e| bad(format!("LAZ chunk table: {e}")))?;
    check_entries(entries.as_ref(), vlr, chunks, count, size - data)
}

/// Where the chunk table starts: the offset at the start of the point data, or, from a
/// streaming writer, in the file's last 8 bytes; an error when it lies outside the file.
fn table_offset<R: Read + Seek>(r: &mut R, data: u64, size: u64) -> Result<u64> {
    r.seek(SeekFrom::Start(data))?;
    let mut raw = [0u8; 8];
    r.read_exact(&mut raw)?;
    let mut table = i64::from_le_bytes(raw);
    if table <= data as i64 {
        // Written by a streaming writer: the offset is the file's last 8 bytes.
        r.seek(SeekFrom::End(-8))?;
        r.read_exact(&mut raw)?;
        table = i64::from_le_bytes(raw);
    }
    u64::try_from(table)
        .ok()
        .filter(|t| *t > data && t.saturating_add(8) <= size)
        .ok_or_else(|| bad("LAZ chunk table is missing or lies outside the file"))
}

/// The number of chunks the table at `table` lists, refused when zero or more than the
/// points (or the bytes) could fill, or when the fixed chunk size is beyond any writer's.
fn chunk_count<R: Read + Seek>(
    r: &mut R,
    vlr: &laz::LazVlr,
    table: u64,
    (count, data, size, record): (u64, u64, u64, u64),
) -> Result<u64> {
    r.seek(SeekFrom::Start(table + 4))?;
    let mut n = [0u8; 4];
    r.read_exact(&mut n)?;
    let chunks = u64::from(u32::from_le_bytes(n));
    // Each chunk holds at least one point, stored raw at its start.
    let limit = count.min((size - data) / record.max(1)).min(MAX_CHUNKS);
    if chunks == 0 || chunks > limit {
        return Err(bad(format!(
            "LAZ chunk table lists {chunks} chunks for {count} points in {} bytes",
            size - data
        )));
    }
    if !vlr.uses_variable_size_chunks() && u64::from(vlr.chunk_size()) > MAX_CHUNK_POINTS {
        return Err(bad(format!(
            "LAZ chunk size {} is beyond any writer's ({MAX_CHUNK_POINTS} at most)",
            vlr.chunk_size()
        )));
    }
    Ok(chunks)
}

/// The chunk entries must each be plausible, fit in the `data_bytes` after the header, and
/// hold exactly the `count` points declared.
fn check_entries(
    entries: &[laz::laszip::ChunkTableEntry],
    vlr: &laz::LazVlr,
    chunks: u64,
    count: u64,
    data_bytes: u64,
) -> Result<()> {
    if let Some(e) = entries.iter().find(|e| {
        e.point_count > MAX_CHUNK_POINTS
            || e.point_count as f64 * LAZ_MIN_BYTES_PER_POINT > e.byte_count as f64 + 1.0
    }) {
        return Err(bad(format!(
            "a LAZ chunk declares {} points in {} bytes",
            e.point_count, e.byte_count
        )));
    }
    let bytes: u64 = entries
        .iter()
        .map(|e| e.byte_count)
        .fold(0u64, u64::saturating_add);
    if bytes > data_bytes {
        return Err(bad(format!(
            "LAZ chunks hold {bytes} bytes, more than the file's {data_bytes}"
        )));
    }
    let points = if vlr.uses_variable_size_chunks() {
        entries
            .iter()
            .map(|e| e.point_count)
            .fold(0u64, u64::saturating_add)
    } else {
        let per = u64::from(vlr.chunk_size());
        if chunks != count.div_ceil(per.max(1)) {
            return Err(bad(format!(
                "LAZ chunk table lists {chunks} chunks of {per} points, but the header declares {count} points"
            )));
        }
        count
    };
    if points != count {
        return Err(bad(format!(
            "LAZ chunks hold {points} points, the header declares {count}"
        )));
    }
    Ok(())
}

/// Reads every point, in 1 M-point chunks, into a cloud (origin from the header bounds), with
/// intensity, GPS time and colour when `attrs`. A file holding more than `max_points` is
/// refused before it outgrows the caller's memory.
pub fn read(path: &Path, scan: u16, max_points: u64, attrs: bool) -> Result<Cloud> {
    let file =
        std::fs::File::open(path).map_err(|e| Error::Format(format!("{}: {e}", path.display())))?;
    read_from(BufReader::new(file), scan, max_points, attrs).map_err(|e| match e {
        Error::Format(m) => Error::Format(format!("{}: {m}", path.display())),
        other => other,
    })
}

/// [`read`] on any seekable source.
pub fn read_from<R: Read + Seek + Send + Sync + 'static>(
    r: R,
    scan: u16,
    max_points: u64,
    attrs: bool,
) -> Result<Cloud> {
    read_in(r, scan, max_points, attrs, None)
}

/// The points of the file at `path` inside any of `windows` (one frame, the first's), in that
/// frame: what one tile reads, its core and buffer and the plot's survey blocks. The file is
/// streamed in chunks, so memory follows the windows' points, not the file's; a file with none
/// of them gives an empty cloud. `max_points` bounds the points kept.
pub fn read_window(
    path: &Path,
    scan: u16,
    max_points: u64,
    attrs: bool,
    windows: &[Window],
) -> Result<Cloud> {
    if windows.is_empty() {
        return Err(Error::invalid("no window to read"));
    }
    let file =
        std::fs::File::open(path).map_err(|e| Error::Format(format!("{}: {e}", path.display())))?;
    read_in(BufReader::new(file), scan, max_points, attrs, Some(windows)).map_err(|e| match e {
        Error::Format(m) => Error::Format(format!("{}: {m}", path.display())),
        other => other,
    })
}

/// Reads the checked file's points (those in `window` when given, a non-empty set of boxes in
/// one frame) into a cloud, refusing more than `max_points`.
fn read_in<R: Read + Seek + Send + Sync + 'static>(
    mut r: R,
    scan: u16,
    max_points: u64,
    attrs: bool,
    window: Option<&[Window]>,
) -> Result<Cloud> {
    let checked = check(&mut r)?;
    if window.is_none() && checked.count > max_points {
        return Err(bad(format!(
            "holds {} points, more than the {max_points} the job's memory budget allows",
            checked.count
        )));
    }
    r.seek(SeekFrom::Start(0))?;
    let mut reader = Reader::new(r)?;
    let h = reader.header();
    let b = h.bounds();
    let origin = match window.and_then(|w| w.first()) {
        Some(w) => w.origin,
        None => [b.min.x.floor(), b.min.y.floor(), b.min.z.floor()],
    };
    let mut cloud = Cloud::with_origin(origin);
    if window.is_none() {
        // The count passed the checks above, so it is bounded by the file's bytes.
        cloud.xyz.reserve(checked.count as usize);
        cloud.scan.reserve(checked.count as usize);
        cloud.class.reserve(checked.count as usize);
    }
    let mut buf = las::PointDataBuilder::new().for_header(h).build();
    debug_assert_eq!(buf.record_len(), checked.record_length as usize);
    // Per point of a chunk: kept (in the window); empty when every point is kept.
    let mut keep: Vec<bool> = Vec::new();
    loop {
        let got = reader.fill_points(CHUNK, &mut buf)?;
        if got == 0 {
            break;
        }
        append(&mut cloud, &buf, window, &mut keep, scan);
        if attrs {
            append_attrs(&mut cloud, &buf, &keep);
        }
        if cloud.len() as u64 > max_points {
            return Err(bad(format!(
                "holds more than the {max_points} points the job's memory budget allows"
            )));
        }
    }
    if window.is_some() {
        cloud.attrs.drop_blank();
        return Ok(cloud);
    }
    if cloud.is_empty() {
        return Err(bad("no points"));
    }
    cloud.attrs.drop_blank();
    Ok(reanchored(cloud, origin, scan))
}

/// Appends a chunk's points to `cloud`: all of them, or those inside any box of `window` (in
/// the cloud's frame, with `keep` marking which).
fn append(
    cloud: &mut Cloud,
    buf: &las::PointData,
    window: Option<&[Window]>,
    keep: &mut Vec<bool>,
    scan: u16,
) {
    let points = buf.x().zip(buf.y()).zip(buf.z()).zip(buf.classification());
    match window {
        None => {
            for (((x, y), z), c) in points {
                cloud.push_world([x, y, z], scan, c);
            }
        }
        Some(w) => {
            keep.clear();
            for (((x, y), z), c) in points {
                let q = local(&[x, y, z], &cloud.origin);
                let inside = w.iter().any(|w| w.holds(q));
                keep.push(inside);
                if inside {
                    cloud.xyz.push(q);
                    cloud.scan.push(scan);
                    cloud.class.push(c);
                }
            }
        }
    }
}

/// Appends the intensity, GPS time and colour of a chunk's kept points.
fn append_attrs(cloud: &mut Cloud, buf: &las::PointData, keep: &[bool]) {
    let a = &mut cloud.attrs;
    a.intensity.extend(kept(buf.intensity(), keep));
    if let Some(t) = buf.gps_time() {
        a.gps_time.extend(kept(t, keep));
    }
    if let Some(c) = buf.rgb() {
        a.rgb.extend(kept(c, keep).map(|(r, g, b)| [r, g, b]));
    }
}

/// The cloud about its data's own floored minimum when the header bounds (which gave
/// `origin`) are stale and the data fall below them; else the cloud as it is.
fn reanchored(mut cloud: Cloud, origin: [f64; 3], scan: u16) -> Cloud {
    let data_origin = crate::cloud::floor_min((0..cloud.len()).map(|i| cloud.world(i)));
    if data_origin != origin {
        let world: Vec<[f64; 3]> = (0..cloud.len()).map(|i| cloud.world(i)).collect();
        let class = std::mem::take(&mut cloud.class);
        let attrs = std::mem::take(&mut cloud.attrs);
        cloud = Cloud::from_world(&world, scan);
        cloud.class = class;
        cloud.attrs = attrs;
    }
    cloud
}

/// The values of a chunk whose points are kept (`keep` empty: all of them).
fn kept<T>(values: impl Iterator<Item = T>, keep: &[bool]) -> impl Iterator<Item = T> {
    values
        .enumerate()
        .filter(move |(i, _)| keep.get(*i).is_none_or(|k| *k))
        .map(|(_, v)| v)
}

/// Writes a cloud as LAS/LAZ (by extension) with 0.1 mm scale, LAS 1.2, the smallest point
/// format that holds the cloud's attributes (0–3: synthetic scans and benchmarks); the scan
/// index goes to `point_source_id`. Product outputs use [`write_with`].
pub fn write(path: &Path, cloud: &Cloud) -> Result<()> {
    let mut builder = las::Builder::from((1, 2));
    let a = &cloud.attrs;
    let format = match (a.gps_time.is_empty(), a.rgb.is_empty()) {
        (true, true) => 0,
        (false, true) => 1,
        (true, false) => 2,
        (false, false) => 3,
    };
    builder.point_format = las::point::Format::new(format)?;
    builder.transforms = transforms(cloud);
    let mut w = las::Writer::from_path(path, builder.into_header()?)?;
    for i in 0..cloud.len() {
        w.write_point(point(cloud, i, false))?;
    }
    w.close()?;
    Ok(())
}

/// Point `i` of `cloud` with its scan index and attributes; `timed` formats need a time
/// even where the cloud carries none (0 then).
fn point(cloud: &Cloud, i: usize, timed: bool) -> las::Point {
    let p = cloud.world(i);
    let a = &cloud.attrs;
    let gps_time = a.gps_time.get(i).copied().or(timed.then_some(0.0));
    las::Point {
        x: p[0],
        y: p[1],
        z: p[2],
        intensity: a.intensity.get(i).copied().unwrap_or(0),
        point_source_id: cloud.scan[i],
        gps_time,
        color: a
            .rgb
            .get(i)
            .map(|&[red, green, blue]| las::Color { red, green, blue }),
        ..Default::default()
    }
}

/// 0.1 mm steps around the cloud's origin.
fn transforms(cloud: &Cloud) -> las::Vector<las::Transform> {
    let t = |offset: f64| las::Transform {
        scale: 0.0001,
        offset,
    };
    las::Vector {
        x: t(cloud.origin[0]),
        y: t(cloud.origin[1]),
        z: t(cloud.origin[2]),
    }
}

/// Per-point attributes written as extra-bytes dimensions.
#[derive(Default)]
pub struct Extras<'a> {
    /// Tree id per point (`treeID`, lidR's name; 0 for none).
    pub tree: Option<&'a [u32]>,
    /// Height above ground per point (`HeightAboveGround`, PDAL's name; m).
    pub hag: Option<&'a [f32]>,
    /// Wood/leaf label per point (`Wood`: 1 wood, 0 leaf).
    pub wood: Option<&'a [bool]>,
    /// Further dimensions, after those above.
    pub more: Vec<Dim<'a>>,
}

/// One extra-bytes dimension: its name and description (31 bytes each at most) and one value
/// per point.
#[derive(Clone, Copy)]
pub struct Dim<'a> {
    /// What readers find it by (laspy, PDAL, lidR).
    pub name: &'a str,
    /// A line on what it holds, with its unit.
    pub description: &'a str,
    /// One value per point.
    pub values: Values<'a>,
}

/// The values of a [`Dim`]; a point beyond the slice gets 0 (NaN for floats).
#[derive(Clone, Copy)]
pub enum Values<'a> {
    /// Stored as an unsigned byte, 1 for true.
    Bool(&'a [bool]),
    /// Unsigned 32-bit integers.
    U32(&'a [u32]),
    /// 32-bit floats.
    F32(&'a [f32]),
}

impl Values<'_> {
    /// The LAS 1.4 extra-bytes data type (1 unsigned char, 5 unsigned long, 9 float).
    fn data_type(self) -> u8 {
        match self {
            Values::Bool(_) => 1,
            Values::U32(_) => 5,
            Values::F32(_) => 9,
        }
    }

    fn size(self) -> u16 {
        match self {
            Values::Bool(_) => 1,
            Values::U32(_) | Values::F32(_) => 4,
        }
    }

    fn push(self, i: usize, out: &mut Vec<u8>) {
        match self {
            Values::Bool(v) => out.push(u8::from(v.get(i).copied().unwrap_or(false))),
            Values::U32(v) => out.extend(v.get(i).copied().unwrap_or(0).to_le_bytes()),
            Values::F32(v) => out.extend(v.get(i).copied().unwrap_or(f32::NAN).to_le_bytes()),
        }
    }
}

impl<'a> Extras<'a> {
    /// Every dimension in file order.
    fn dims(&self) -> Vec<Dim<'a>> {
        let mut dims = Vec::new();
        if let Some(t) = self.tree {
            dims.push(Dim {
                name: "treeID",
                description: "tree id (0: none)",
                values: Values::U32(t),
            });
        }
        if let Some(h) = self.hag {
            dims.push(Dim {
                name: "HeightAboveGround",
                description: "height above the DTM (m)",
                values: Values::F32(h),
            });
        }
        if let Some(w) = self.wood {
            dims.push(Dim {
                name: "Wood",
                description: "1 wood, 0 leaf",
                values: Values::Bool(w),
            });
        }
        dims.extend(self.more.iter().copied());
        dims
    }
}

/// One 192-byte extra-bytes descriptor (LASF_Spec record 4): type, name, description; no
/// scale, offset or no-data value.
fn descriptor(data_type: u8, name: &str, description: &str) -> Vec<u8> {
    let mut d = vec![0u8; 192];
    d[2] = data_type;
    let put = |d: &mut Vec<u8>, at: usize, s: &str| {
        let b = &s.as_bytes()[..s.len().min(31)];
        d[at..at + b.len()].copy_from_slice(b);
    };
    put(&mut d, 4, name);
    put(&mut d, 160, description);
    d
}

/// Writes a cloud as LAS 1.4 / LAZ (by extension), point format 6 (7 when the cloud has
/// colours), 0.1 mm scale: the scan index in `point_source_id`, the cloud's ASPRS classes,
/// intensity and time as read, the CRS as a WKT record when known, and `extras` as
/// extra-bytes dimensions described by name (lidR, PDAL and laspy read them).
pub fn write_with(path: &Path, cloud: &Cloud, wkt: Option<&str>, extras: &Extras) -> Result<()> {
    let mut builder = las::Builder::from((1, 4));
    let coloured = !cloud.attrs.rgb.is_empty();
    let mut format = las::point::Format::new(if coloured { 7 } else { 6 })?;
    let dims = extras.dims();
    let described: Vec<u8> = dims
        .iter()
        .flat_map(|d| descriptor(d.values.data_type(), d.name, d.description))
        .collect();
    format.extra_bytes = dims.iter().map(|d| d.values.size()).sum();
    builder.point_format = format;
    builder.transforms = transforms(cloud);
    builder.generating_software = format!("tlscarbon {}", env!("CARGO_PKG_VERSION"));
    if !described.is_empty() {
        builder.vlrs.push(las::Vlr {
            user_id: "LASF_Spec".into(),
            record_id: 4,
            description: "extra bytes".into(),
            data: described,
        });
    }
    if let Some(wkt) = wkt {
        builder.vlrs.push(las::Vlr {
            user_id: "LASF_Projection".into(),
            record_id: 2112,
            description: "OGC WKT".into(),
            data: wkt.as_bytes().to_vec(),
        });
        builder.has_wkt_crs = true;
    }
    let mut w = las::Writer::from_path(path, builder.into_header()?)?;
    let mut written = || -> las::Result<()> {
        for i in 0..cloud.len() {
            let mut extra = Vec::with_capacity(usize::from(format.extra_bytes));
            for d in &dims {
                d.values.push(i, &mut extra);
            }
            w.write_point(las::Point {
                classification: las::point::Classification::new(cloud.class[i])?,
                extra_bytes: extra,
                ..point(cloud, i, true)
            })?;
        }
        w.close()
    };
    if let Err(e) = written() {
        // las's Drop closes an unclosed writer again and panics on the same error (a full
        // disk): the writer goes without its Drop, its file handle with it, the file removed.
        std::mem::forget(w);
        let _ = std::fs::remove_file(path);
        return Err(e.into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A window read streams the file and keeps exactly what cutting the whole cloud keeps:
    /// the same local coordinates in the shared frame, and each kept point's attributes.
    #[test]
    fn a_window_read_equals_the_whole_read_cut() {
        let world: Vec<[f64; 3]> = (0..3000)
            .map(|i| {
                let t = i as f64;
                [
                    500_000.0 + (t * 0.37) % 40.0,
                    6_000_000.0 + (t * 0.73) % 30.0,
                    100.0 + t % 7.0,
                ]
            })
            .collect();
        let mut c = Cloud::from_world(&world, 0);
        c.attrs.intensity = (0..3000).map(|i| (i % 997) as u16 + 1).collect();
        c.attrs.gps_time = (0..3000).map(|i| i as f64 * 0.5 + 1.0).collect();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.las");
        write(&path, &c).unwrap();
        let whole = read(&path, 0, u64::MAX, true).unwrap();
        let w = Window {
            origin: whole.origin,
            lo: [10.0, 5.0],
            hi: [25.0, f32::INFINITY],
        };
        let keep: Vec<bool> = whole.xyz.iter().map(|q| w.holds(*q)).collect();
        let want = whole.select(&keep);
        let got = read_window(&path, 0, u64::MAX, true, std::slice::from_ref(&w)).unwrap();
        assert!(want.len() > 500 && want.len() < 2500, "{}", want.len());
        assert_eq!(got.origin, want.origin);
        assert_eq!(got.xyz, want.xyz);
        assert_eq!(got.attrs, want.attrs);
        // The budget bounds the points kept, not the file's.
        assert!(read_window(&path, 0, want.len() as u64, true, std::slice::from_ref(&w)).is_ok());
        assert!(
            read_window(
                &path,
                0,
                want.len() as u64 - 1,
                true,
                std::slice::from_ref(&w)
            )
            .is_err()
        );
    }
}
