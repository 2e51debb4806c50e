//! Encoded images of recent requests, bounded by their total size, least recently used
//! first out. Keys hold the store generation, so a new layer never serves an old image.

use std::collections::VecDeque;
use std::sync::Arc;

/// An encoded image and the headers that describe it.
#[derive(Debug, Clone)]
pub struct Entry {
    pub png: Arc<Vec<u8>>,
    pub headers: Vec<(&'static str, String)>,
}

pub struct Cache {
    max_bytes: usize,
    bytes: usize,
    /// Least recently used first.
    entries: VecDeque<(String, Entry)>,
}

impl Cache {
    pub fn new(max_bytes: usize) -> Cache {
        Cache {
            max_bytes,
            bytes: 0,
            entries: VecDeque::new(),
        }
    }

    pub fn get(&mut self, key: &str) -> Option<Entry> {
        let i = self.entries.iter().position(|(k, _)| k == key)?;
        let e = self.entries.remove(i)?;
        let out = e.1.clone();
        self.entries.push_back(e);
        Some(out)
    }

    pub fn put(&mut self, key: String, entry: Entry) {
        let n = entry.png.len();
        if n > self.max_bytes {
            return;
        }
        if let Some(i) = self.entries.iter().position(|(k, _)| *k == key)
            && let Some((_, old)) = self.entries.remove(i)
        {
            self.bytes -= old.png.len();
        }
        while self.bytes + n > self.max_bytes {
            match self.entries.pop_front() {
                Some((_, old)) => self.bytes -= old.png.len(),
                None => break,
            }
        }
        self.bytes += n;
        self.entries.push_back((key, entry));
    }

    #[cfg(test)]
    pub fn bytes(&self) -> usize {
        self.bytes
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn entry(n: usize) -> Entry {
        Entry {
            png: Arc::new(vec![0; n]),
            headers: Vec::new(),
        }
    }

    #[test]
    fn evicts_the_least_recently_used_within_its_bytes() {
        let mut c = Cache::new(100);
        c.put("a".into(), entry(40));
        c.put("b".into(), entry(40));
        assert!(c.get("a").is_some());
        // 40 + 40 + 40 > 100: b, used longest ago, goes.
        c.put("c".into(), entry(40));
        assert!(c.get("b").is_none());
        assert!(c.get("a").is_some() && c.get("c").is_some());
        assert_eq!(c.bytes(), 80);
        // Too big for the whole cache: not kept, nothing evicted.
        c.put("d".into(), entry(101));
        assert!(c.get("d").is_none());
        assert_eq!(c.bytes(), 80);
        // Replacing a key does not count it twice.
        c.put("a".into(), entry(50));
        assert_eq!(c.bytes(), 90);
    }
}
