pub struct PaperPlaceholder;
