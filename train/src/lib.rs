//! relockit's training stage (to come): a Siamese U-Net producing feature pyramids, trained with the
//! Gauss-Newton loss and the pixelwise contrastive loss of GN-Net.
