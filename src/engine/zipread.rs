//! A bounded reader of the zip archives PyTorch writes (`torch.save`), over bytes in memory.
//!
//! Nothing here trusts the archive: the number of entries is checked against [`MAX_ENTRIES`]
//! before the central directory is walked, every offset and size is checked against the bytes
//! that are really there, and entries are borrowed slices of the upload, never copies. Only
//! *stored* (uncompressed) entries can be read, which is what `torch.save` and
//! Stable-Baselines3's `model.save` write; a compressed entry is an error naming its method.
//! Zip64 records are followed, since torch writes them for large archives.

use crate::error::{Error, Result};

/// Entries an archive may hold. A torch checkpoint holds one per tensor storage plus a handful;
/// a policy with more than this many storages is past every other limit anyway.
pub const MAX_ENTRIES: usize = 65_536;

/// One stored entry: its name and its bytes inside the archive.
pub struct Entry<'a> {
    pub name: String,
    pub data: &'a [u8],
}

/// The entries of an archive, in central-directory order.
pub struct Archive<'a> {
    pub entries: Vec<Entry<'a>>,
    /// Name → index of its first entry (lookups are per tensor: keep them O(1)).
    index: std::collections::HashMap<String, usize>,
}

fn bad(what: impl std::fmt::Display) -> Error {
    Error::policy_format(format!("not a readable zip archive ({what})"))
}

fn u16_at(b: &[u8], at: usize) -> Result<u16> {
    b.get(at..at + 2).map(|s| u16::from_le_bytes([s[0], s[1]])).ok_or_else(|| bad("truncated record"))
}

fn u32_at(b: &[u8], at: usize) -> Result<u32> {
    b.get(at..at + 4).map(|s| u32::from_le_bytes(s.try_into().unwrap())).ok_or_else(|| bad("truncated record"))
}

fn u64_at(b: &[u8], at: usize) -> Result<u64> {
    b.get(at..at + 8).map(|s| u64::from_le_bytes(s.try_into().unwrap())).ok_or_else(|| bad("truncated record"))
}

fn to_usize(v: u64) -> Result<usize> {
    usize::try_from(v).map_err(|_| bad("offset out of range"))
}

/// Where the central directory is and how many entries it declares.
struct Directory {
    offset: usize,
    size: usize,
    entries: usize,
}

const EOCD_SIG: u32 = 0x0605_4b50;
const EOCD64_LOCATOR_SIG: u32 = 0x0706_4b50;
const EOCD64_SIG: u32 = 0x0606_4b50;
const CENTRAL_SIG: u32 = 0x0201_4b50;
const LOCAL_SIG: u32 = 0x0403_4b50;

fn find_directory(b: &[u8]) -> Result<Directory> {
    // The end record is 22 bytes plus a comment of at most 65535 bytes.
    let lowest = b.len().saturating_sub(22 + 65_535);
    let eocd = (lowest..=b.len().saturating_sub(22))
        .rev()
        .find(|&i| b.len() >= 22 && u32_at(b, i).ok() == Some(EOCD_SIG))
        .ok_or_else(|| bad("no end-of-central-directory record"))?;
    let mut dir = Directory { entries: u16_at(b, eocd + 10)? as usize, size: u32_at(b, eocd + 12)? as usize, offset: u32_at(b, eocd + 16)? as usize };
    let zip64 = dir.entries == 0xFFFF || dir.size == 0xFFFF_FFFF || dir.offset == 0xFFFF_FFFF;
    if zip64 && eocd >= 20 && u32_at(b, eocd - 20)? == EOCD64_LOCATOR_SIG {
        let at = to_usize(u64_at(b, eocd - 20 + 8)?)?;
        if u32_at(b, at)? != EOCD64_SIG {
            return Err(bad("broken zip64 end record"));
        }
        dir.entries = to_usize(u64_at(b, at + 32)?)?;
        dir.size = to_usize(u64_at(b, at + 40)?)?;
        dir.offset = to_usize(u64_at(b, at + 48)?)?;
    }
    if dir.entries > MAX_ENTRIES {
        return Err(Error::LimitExceeded {
            field: "zip_entries".into(),
            message: format!("the archive declares {} entries; at most {MAX_ENTRIES} are read", dir.entries),
        });
    }
    if dir.offset.checked_add(dir.size).is_none_or(|end| end > b.len()) {
        return Err(bad("the central directory lies outside the file"));
    }
    Ok(dir)
}

/// Sizes and offset of an entry, with zip64 extra fields applied where the 32-bit ones overflow.
fn zip64_fields(extra: &[u8], mut size: u64, mut csize: u64, mut offset: u64) -> Result<(u64, u64, u64)> {
    let mut i = 0;
    while i + 4 <= extra.len() {
        let id = u16_at(extra, i)?;
        let len = u16_at(extra, i + 2)? as usize;
        let body = extra.get(i + 4..i + 4 + len).ok_or_else(|| bad("truncated extra field"))?;
        if id == 0x0001 {
            let mut j = 0;
            for field in [&mut size, &mut csize, &mut offset] {
                if *field == 0xFFFF_FFFF {
                    *field = u64_at(body, j)?;
                    j += 8;
                }
            }
        }
        i += 4 + len;
    }
    Ok((size, csize, offset))
}

impl<'a> Archive<'a> {
    /// Reads the central directory of `b`. Fails on anything that does not add up.
    pub fn parse(b: &'a [u8]) -> Result<Self> {
        let dir = find_directory(b)?;
        let mut entries = Vec::with_capacity(dir.entries);
        let mut at = dir.offset;
        let end = dir.offset + dir.size;
        for _ in 0..dir.entries {
            if at + 46 > end || u32_at(b, at)? != CENTRAL_SIG {
                return Err(bad("broken central directory"));
            }
            let flags = u16_at(b, at + 8)?;
            let method = u16_at(b, at + 10)?;
            let csize = u32_at(b, at + 20)? as u64;
            let size = u32_at(b, at + 24)? as u64;
            let name_len = u16_at(b, at + 28)? as usize;
            let extra_len = u16_at(b, at + 30)? as usize;
            let comment_len = u16_at(b, at + 32)? as usize;
            let offset = u32_at(b, at + 42)? as u64;
            let name_bytes = b.get(at + 46..at + 46 + name_len).ok_or_else(|| bad("truncated entry name"))?;
            let name = String::from_utf8_lossy(name_bytes).into_owned();
            let extra = b.get(at + 46 + name_len..at + 46 + name_len + extra_len).ok_or_else(|| bad("truncated extra field"))?;
            let (size, csize, offset) = zip64_fields(extra, size, csize, offset)?;
            at += 46 + name_len + extra_len + comment_len;
            if flags & 1 != 0 {
                return Err(Error::policy_format(format!("zip entry `{name}` is encrypted")));
            }
            if method != 0 {
                return Err(Error::policy_format(format!(
                    "zip entry `{name}` is compressed (method {method}); only stored entries are read, as torch.save writes them"
                )));
            }
            if size != csize {
                return Err(bad(format!("entry `{name}` is stored but its sizes differ")));
            }
            let local = to_usize(offset)?;
            if u32_at(b, local)? != LOCAL_SIG {
                return Err(bad(format!("entry `{name}` has no local header")));
            }
            let start = local + 30 + u16_at(b, local + 26)? as usize + u16_at(b, local + 28)? as usize;
            let data = start
                .checked_add(to_usize(size)?)
                .and_then(|stop| b.get(start..stop))
                .ok_or_else(|| bad(format!("entry `{name}` runs past the end of the file")))?;
            entries.push(Entry { name, data });
        }
        let mut index = std::collections::HashMap::with_capacity(entries.len());
        for (i, e) in entries.iter().enumerate() {
            // Readers differ on which of two same-named members they take (the first, the
            // last): such an archive has no one meaning, so it is refused.
            if index.insert(e.name.clone(), i).is_some() {
                let shown: String = e.name.chars().take(64).collect();
                return Err(bad(format!("two members are named `{shown}`")));
            }
        }
        Ok(Archive { entries, index })
    }

    pub fn get(&self, name: &str) -> Option<&'a [u8]> {
        self.index.get(name).map(|&i| self.entries[i].data)
    }

    /// The names, for error messages.
    pub fn names(&self) -> Vec<&str> {
        self.entries.iter().map(|e| e.name.as_str()).collect()
    }
}
