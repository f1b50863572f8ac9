"""A PyTorch DRN built from REFERENCE §3 with the reference's module names (§3.12), for
parity and weight-import tests. Test helper only; needs the torch extra."""

import torch
import torch.nn.functional as F
import torchvision
from torch import nn


def _encoder():
    net = torchvision.models.resnet18(weights=None)
    net.conv1 = nn.Conv2d(3, 64, 3, 2, 1, bias=False)  # 3x3 stride-2 stem (pitfall 13)
    del net.fc, net.avgpool
    return net


def _encode(net, x):
    x = net.maxpool(net.relu(net.bn1(net.conv1(x))))
    x1 = net.layer1(x)
    x2 = net.layer2(x1)
    x3 = net.layer3(x2)
    return x1, x2, x3, net.layer4(x3)


class _Reduction(nn.Module):
    def __init__(self, cin, cout):
        super().__init__()
        self.channel_reduction = nn.Sequential(nn.Conv2d(cin, cout, 1), nn.BatchNorm2d(cout), nn.ReLU())

    def forward(self, x):
        return self.channel_reduction(x)


class _ExtendedUpsample(nn.Module):
    def __init__(self, c, size=None):
        super().__init__()
        self.extended_upsample = nn.Sequential(
            nn.Conv2d(c, c // 2, 1), nn.BatchNorm2d(c // 2), nn.ReLU(),
            nn.Conv2d(c // 2, c // 2, 3, padding=1), nn.BatchNorm2d(c // 2), nn.ReLU())
        self.size = size

    def forward(self, x):
        x = self.extended_upsample(x)
        if self.size is not None:
            return F.interpolate(x, size=self.size, mode="bilinear", align_corners=False)
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=False)


def _head(cin, hidden, cout):
    return nn.Sequential(nn.Conv2d(cin, hidden, 3, padding=1), nn.ReLU(), nn.Conv2d(hidden, cout, 1))


class _UpdateBlock(nn.Module):
    def __init__(self):
        super().__init__()
        self.convz = nn.Conv2d(244, 96, 3, padding=1)
        self.convr = nn.Conv2d(244, 96, 3, padding=1)
        self.convq = nn.Conv2d(241, 96, 3, padding=1)
        self.depth_decoder = _head(96, 64, 1)
        self.cvx_mask_decoder = _head(96, 256, 144)
        self.weighted_ls_decoder = _head(96, 64, 1)

    def forward(self, h, d, m, c):
        w = torch.sigmoid(self.weighted_ls_decoder(h))
        hx = torch.cat([h, d, m, c], 1)
        z = torch.sigmoid(self.convz(hx))
        r = torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(torch.cat([r * h, d, m], 1)))
        h = (1 - z) * h + z * q * w * (c[:, :1] - d)
        return h, self.depth_decoder(h), self.cvx_mask_decoder(h)


def convex_up4(d, mask):
    n, _, h, w = d.shape
    mask = torch.softmax(mask.view(n, 1, 9, 4, 4, h, w), dim=2)
    up = F.unfold(d, [3, 3], padding=1).view(n, 1, 9, 1, 1, h, w)
    up = torch.sum(mask * up, dim=2).permute(0, 1, 4, 2, 5, 3)
    return up.reshape(n, 1, 4 * h, 4 * w)


class ReferenceDRN(nn.Module):
    def __init__(self):
        super().__init__()
        self.resnet_rgb, self.resnet_normal, self.resnet_depth = _encoder(), _encoder(), _encoder()
        self.feature1_upsampling = nn.Sequential(_Reduction(192, 96))
        self.feature2_upsampling = nn.Sequential(_Reduction(384, 192), _ExtendedUpsample(192))
        self.feature3_upsampling = nn.Sequential(_Reduction(768, 384), _ExtendedUpsample(384),
                                                 _ExtendedUpsample(192))
        self.feature4_upsampling = nn.Sequential(_Reduction(1536, 768), _ExtendedUpsample(768, (15, 20)),
                                                 _ExtendedUpsample(384), _ExtendedUpsample(192))
        self.depth_feature_concat = _head(96, 64, 1)
        self.depth_upsampling = _head(96, 256, 144)
        self.depth_output_uncertainty = nn.Sequential(
            nn.Conv2d(96, 64, 3, padding=1), nn.ReLU(),
            nn.Upsample(scale_factor=4, mode="bilinear", align_corners=True), nn.Conv2d(64, 1, 1))
        self.update_block = _UpdateBlock()

    def forward(self, image, normal, depth, conf, iterations):
        feats = zip(_encode(self.resnet_rgb, image), _encode(self.resnet_normal, normal),
                    _encode(self.resnet_depth, torch.cat([depth, conf], 1)))
        levels = [torch.cat(f, 1) for f in feats]
        h = (self.feature1_upsampling(levels[0]) + self.feature2_upsampling(levels[1])
             + self.feature3_upsampling(levels[2]) + self.feature4_upsampling(levels[3]))
        d, m = self.depth_feature_concat(h), self.depth_upsampling(h)
        c = torch.cat([F.interpolate(depth, scale_factor=0.25, mode="nearest"),
                       F.interpolate(conf, scale_factor=0.25, mode="bilinear", align_corners=False)], 1)
        depths, log_scales = [convex_up4(d, m)], [self.depth_output_uncertainty(h)]
        for _ in range(iterations):
            h, d, m = self.update_block(h, d, m, c)
            depths.append(convex_up4(d, m))
            log_scales.append(self.depth_output_uncertainty(h))
        return depths, log_scales


def randomised(model, seed=0):
    """Non-trivial BN statistics and affine parameters, so that eval-mode BN is exercised."""
    torch.manual_seed(seed)
    with torch.no_grad():
        for mod in model.modules():
            if isinstance(mod, nn.BatchNorm2d):
                mod.running_mean.uniform_(-0.2, 0.2)
                mod.running_var.uniform_(0.5, 1.5)
                mod.weight.uniform_(0.5, 1.5)
                mod.bias.uniform_(-0.2, 0.2)
    return model.eval()
