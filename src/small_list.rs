//! `SmallList`: a fixed-capacity inline list for the actions of one event (no heap on the
//! control path). Owns nothing but its items. Must never: allocate, or silently drop an item
//! in a debug build (overflow is a bug of its user and asserts there).

/// At most `N` items of a `Copy` type, inline.
#[derive(Debug, Clone, Copy)]
pub struct SmallList<T: Copy, const N: usize> {
    buf: [Option<T>; N],
    len: usize,
}

impl<T: Copy, const N: usize> Default for SmallList<T, N> {
    fn default() -> Self {
        Self { buf: [None; N], len: 0 }
    }
}

impl<T: Copy, const N: usize> SmallList<T, N> {
    /// Appends `item` (in release builds an item beyond `N` is dropped; debug builds assert).
    pub fn push(&mut self, item: T) {
        debug_assert!(self.len < N, "more than {N} items for one event");
        if self.len < N {
            self.buf[self.len] = Some(item);
            self.len += 1;
        }
    }

    pub fn iter(&self) -> impl Iterator<Item = T> + '_ {
        self.buf[..self.len].iter().flatten().copied()
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }
}

impl<T: Copy + PartialEq, const N: usize> SmallList<T, N> {
    pub fn contains(&self, item: &T) -> bool {
        self.iter().any(|x| x == *item)
    }
}
