//! (recipe: being written.)
