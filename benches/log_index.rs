//! What an MCAP log costs in memory as it grows: the `mcap` writer keeps
//! one chunk index per chunk until the summary is written at the end, so a
//! long run's writer grows with its chunk count. This counts the heap the
//! writer holds after N chunks of the log's shape (10 channels, a chunk
//! finished at each flush, as `src/log/writer.rs` does every 0.5 s), with
//! and without the per-chunk message indexes, so the soak's resident-memory
//! growth can be told apart from a leak. `cargo bench --bench log_index`.

use std::alloc::{GlobalAlloc, Layout, System};
use std::collections::BTreeMap;
use std::io::{Seek, SeekFrom, Write};
use std::sync::atomic::{AtomicIsize, Ordering};

struct Counting;

static LIVE: AtomicIsize = AtomicIsize::new(0);

// SAFETY: forwards to the system allocator, counting bytes on the way.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LIVE.fetch_add(layout.size() as isize, Ordering::Relaxed);
        // SAFETY: the caller's layout, passed on unchanged.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size() as isize, Ordering::Relaxed);
        // SAFETY: ptr came from alloc with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LIVE.fetch_add(
            new_size as isize - layout.size() as isize,
            Ordering::Relaxed,
        );
        // SAFETY: as for alloc and dealloc.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// A seekable sink that keeps nothing: the file's bytes are not the
/// question.
#[derive(Default)]
struct Discard {
    position: u64,
    end: u64,
}

impl Write for Discard {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.position += buf.len() as u64;
        self.end = self.end.max(self.position);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Seek for Discard {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        self.position = match to {
            SeekFrom::Start(p) => p,
            SeekFrom::End(d) => self.end.saturating_add_signed(d),
            SeekFrom::Current(d) => self.position.saturating_add_signed(d),
        };
        Ok(self.position)
    }
}

/// Heap the writer holds after `chunks` chunks, bytes.
fn held_after(chunks: usize, message_indexes: bool) -> isize {
    let mut writer = mcap::WriteOptions::new()
        .compression(Some(mcap::Compression::Zstd))
        .compression_threads(0)
        .chunk_size(Some(4 << 20))
        .emit_message_indexes(message_indexes)
        .create(Discard::default())
        .unwrap();
    let channels: Vec<u16> = (0..10)
        .map(|i| {
            let schema = writer
                .add_schema(&format!("tether.v1.S{i}"), "protobuf", &[0u8; 64])
                .unwrap();
            writer
                .add_channel(schema, &format!("/topic/{i}"), "protobuf", &BTreeMap::new())
                .unwrap()
        })
        .collect();
    let payload = [7u8; 48];
    let mut sequence = 0u32;
    let mut chunk = |writer: &mut mcap::Writer<Discard>| {
        for &channel in &channels {
            for _ in 0..20 {
                sequence += 1;
                let header = mcap::records::MessageHeader {
                    channel_id: channel,
                    sequence,
                    log_time: u64::from(sequence),
                    publish_time: u64::from(sequence),
                };
                writer.write_to_known_channel(&header, &payload).unwrap();
            }
        }
        writer.flush().unwrap();
    };
    // Warm up: buffers and the compressor reach their working size.
    for _ in 0..100 {
        chunk(&mut writer);
    }
    let before = LIVE.load(Ordering::Relaxed);
    for _ in 0..chunks {
        chunk(&mut writer);
    }
    let after = LIVE.load(Ordering::Relaxed);
    writer.finish().unwrap();
    after - before
}

fn main() {
    // An hour of chunks at the log's 0.5 s flush.
    let hour: usize = 7200;
    println!("mcap writer heap growth over {hour} chunks (an hour at one chunk per 0.5 s):");
    for message_indexes in [true, false] {
        let grown = held_after(hour, message_indexes);
        println!(
            "  message indexes {}: {:.3} MiB, {:.0} B per chunk",
            if message_indexes { "on " } else { "off" },
            grown as f64 / 1048576.0,
            grown as f64 / hour as f64
        );
    }
}
