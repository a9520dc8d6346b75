//! `tether export LOG --csv DIR`: one CSV per channel, a column per field,
//! the unit in each column's header.
//!
//! The columns come from the schema the log itself carries (decoded with
//! prost-reflect), so a field added to `tether.proto` exports without a
//! change here. Enums are written by name (`TRIAL_END`, not 2), and
//! trials are numbered from 1, as the run's summary numbers them (the log
//! stores them from 0).

use std::io::Write;

use anyhow::{Context, Result, anyhow};
use prost_reflect::{DescriptorPool, DynamicMessage, FieldDescriptor, Kind, Value};

use crate::cli::ExportArgs;
use crate::log::{FILE_DESCRIPTOR_SET, read_log, topics};

/// The unit a field's name ends in, as a header shows it.
pub fn unit_of(field: &str) -> Option<&'static str> {
    const SUFFIXES: [(&str, &str); 12] = [
        ("_rad_per_s2", "rad/s^2"),
        ("_m_per_s2", "m/s^2"),
        ("_rad_per_s", "rad/s"),
        ("_m_per_s", "m/s"),
        ("_n_m", "N m"),
        ("_rad", "rad"),
        ("_hz", "Hz"),
        ("_ns", "ns"),
        ("_us", "us"),
        ("_n", "N"),
        ("_m", "m"),
        ("_s", "s"),
    ];
    SUFFIXES
        .iter()
        .find(|(suffix, _)| field.ends_with(suffix))
        .map(|(_, unit)| *unit)
}

/// A column: a scalar field and its header.
struct Column {
    field: FieldDescriptor,
    header: String,
}

fn columns(message: &prost_reflect::MessageDescriptor) -> Vec<Column> {
    message
        .fields()
        // Nested histograms stay in the log; their totals are in the
        // scalar fields beside them.
        .filter(|field| !matches!(field.kind(), Kind::Message(_)) && !field.is_list())
        .map(|field| {
            let name = field.name();
            let header = match unit_of(name) {
                Some(unit) => format!("{name} ({unit})"),
                None => name.to_string(),
            };
            Column { field, header }
        })
        .collect()
}

/// Writes one cell's text.
fn cell(out: &mut impl Write, field: &FieldDescriptor, value: &Value) -> std::io::Result<()> {
    match value {
        Value::U32(trial) if field.name() == "trial" => write!(out, "{}", u64::from(*trial) + 1),
        Value::EnumNumber(n) => match field.kind() {
            Kind::Enum(e) => match e.get_value(*n) {
                Some(v) => out.write_all(v.name().as_bytes()),
                None => write!(out, "{n}"),
            },
            _ => write!(out, "{n}"),
        },
        Value::Bool(b) => write!(out, "{}", u8::from(*b)),
        Value::I32(v) => write!(out, "{v}"),
        Value::I64(v) => write!(out, "{v}"),
        Value::U32(v) => write!(out, "{v}"),
        Value::U64(v) => write!(out, "{v}"),
        // Shortest text that reads back to the same bits.
        Value::F64(v) => write!(out, "{v:?}"),
        Value::F32(v) => write!(out, "{v:?}"),
        Value::String(s) => write!(out, "\"{}\"", s.replace('"', "\"\"")),
        other => write!(out, "{other:?}"),
    }
}

pub fn run(args: ExportArgs) -> Result<()> {
    let log = read_log(&args.log)?.salvaging();
    if let Some(t) = &log.truncation {
        println!(
            "{} is truncated ({t}): exporting its complete records",
            args.log.display(),
        );
    }
    let pool = DescriptorPool::decode(FILE_DESCRIPTOR_SET).context("the embedded schema")?;
    std::fs::create_dir_all(&args.csv)
        .with_context(|| format!("cannot create {}", args.csv.display()))?;
    let mut writers = Vec::new();
    for (topic, schema) in topics::ALL {
        let descriptor = pool
            .get_message_by_name(schema)
            .ok_or_else(|| anyhow!("the schema has no {schema}"))?;
        let path = args.csv.join(format!(
            "{}.csv",
            topic.trim_start_matches('/').replace('/', "_")
        ));
        let mut out = std::io::BufWriter::new(
            std::fs::File::create(&path)
                .with_context(|| format!("cannot write {}", path.display()))?,
        );
        let cols = columns(&descriptor);
        let header: Vec<&str> = std::iter::once("log_time (ns)")
            .chain(cols.iter().map(|c| c.header.as_str()))
            .collect();
        writeln!(out, "{}", header.join(","))?;
        writers.push((descriptor, cols, out, path, 0u64));
    }
    let progress = indicatif::ProgressBar::new_spinner();
    progress.set_style(
        indicatif::ProgressStyle::with_template("{spinner} export: {pos} messages, {per_sec}")
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_spinner()),
    );
    let mut exported = 0u64;
    log.for_each_message(|m| -> Result<()> {
        exported += 1;
        if exported.is_multiple_of(65_536) {
            progress.set_position(exported);
        }
        let (descriptor, cols, out, _, rows) = &mut writers[m.topic];
        let message = DynamicMessage::decode(descriptor.clone(), m.data).map_err(|e| {
            anyhow!(
                "{}: message {rows} on {} in the chunk at byte {}: {e}",
                log.part_paths().nth(m.part).unwrap_or(&args.log).display(),
                topics::ALL[m.topic].0,
                m.chunk_offset
            )
        })?;
        write!(out, "{}", m.log_time)?;
        for column in cols.iter() {
            out.write_all(b",")?;
            cell(out, &column.field, &message.get_field(&column.field))?;
        }
        out.write_all(b"\n")?;
        *rows += 1;
        Ok(())
    })?;
    progress.finish_and_clear();
    for (_, _, mut out, path, rows) in writers {
        out.flush()?;
        println!("wrote {} ({rows} rows)", path.display());
    }
    super::report_salvage(&log, "the export")
}
